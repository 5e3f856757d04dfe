"""Load on the labeling service: label submissions and next-pair requests from 32 concurrent
clients (wrk, a second process on loopback) against one uvicorn worker with its SQLite file.

    .venv/bin/python benchmarks/service_load.py [--seconds 10] [--write-docs]

Needs Debian's `wrk` (apt-get install wrk). Afterwards it counts the label rows against the
2xx answers wrk saw: none may be lost or doubled.

- labels: each client is its own annotator and answers pairs it holds a lease on (leased
  ahead in the database, as `next` would have), every request a new submission id, so every
  request is a real insert through the whole path (account, pair and lease, budget, label,
  slot, pair).
- next: leases last 1 ms, so every request claims a slot anew (held-lease query, queue query,
  budget check, compare-and-set, pair view with two signed clip URLs) instead of returning
  the lease already held.
"""

from __future__ import annotations

import argparse
import platform
import re
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.docs_section import write_section
from tests.service_helpers import Service, make_mp4, upload_clip

CLIENTS = 32

LABEL_LUA = r"""
local tokens = {%(tokens)s}
local first_pair = %(first_pair)d
local n_pairs = %(n_pairs)d
local left_clip = %(left_clip)d
local counter = 0
local threads = {}
function setup(thread)
  table.insert(threads, thread)
  thread:set("id", #threads)
end
function init(args)
  me = id
  sent = 0
  ok = 0
  other = 0
  wrk.headers["Authorization"] = "Bearer " .. tokens[me]
  wrk.headers["Content-Type"] = "application/json"
  wrk.method = "POST"
  wrk.path = "/api/annotator/labels"
end
function request()
  -- client k answers pairs k, k + CLIENTS, k + 2 CLIENTS, ...: each pair once
  local pair = first_pair + ((me - 1) + %(clients)d * sent) %% n_pairs
  local body = string.format(
    '{"submission_id":"t%%d-%%d","pair_id":%%d,"choice":"left","left_clip_id":%%d,"answer_ms":1000}',
    me, sent, pair, left_clip)
  sent = sent + 1
  return wrk.format(nil, nil, nil, body)
end
function response(status, headers, body)
  if status == 201 or status == 200 then ok = ok + 1 else other = other + 1 end
end
function done(summary, latency, requests)
  local total_ok, total_other = 0, 0
  for _, t in ipairs(threads) do
    total_ok = total_ok + t:get("ok")
    total_other = total_other + t:get("other")
  end
  io.write(string.format("RESULT ok=%%d other=%%d p50=%%d p99=%%d\n", total_ok, total_other,
    latency:percentile(50), latency:percentile(99)))
end
"""

NEXT_LUA = r"""
local tokens = {%(tokens)s}
local threads = {}
function setup(thread)
  table.insert(threads, thread)
  thread:set("id", #threads)
end
function init(args)
  ok = 0
  other = 0
  wrk.headers["Authorization"] = "Bearer " .. tokens[id]
  wrk.headers["Content-Type"] = "application/json"
  wrk.method = "POST"
  wrk.path = "/api/annotator/next"
  wrk.body = "{}"
end
function response(status, headers, body)
  if status == 200 and string.find(body, '"state":"pair"', 1, true) then ok = ok + 1
  else other = other + 1 end
end
function done(summary, latency, requests)
  local total_ok, total_other = 0, 0
  for _, t in ipairs(threads) do
    total_ok = total_ok + t:get("ok")
    total_other = total_other + t:get("other")
  end
  io.write(string.format("RESULT ok=%%d other=%%d p50=%%d p99=%%d\n", total_ok, total_other,
    latency:percentile(50), latency:percentile(99)))
end
"""


def _seed(svc: Service, n_pairs: int) -> tuple[list[str], int, int]:
    agent = svc.token("agent", "agent")
    tokens = [svc.token(f"client-{i}", "annotator") for i in range(CLIENTS)]
    with httpx.Client(
        base_url=svc.url, headers={"Authorization": f"Bearer {agent}"}, timeout=60
    ) as c:
        exp = c.post(
            "/api/agent/experiments",
            json=dict(
                name="load",
                task="door-close-v3",
                method="ubp2",
                budget=1_000_000,
            ),
        ).json()
        a = upload_clip(c, exp["id"], make_mp4(frames=4, size=16, hue=1))
        b = upload_clip(c, exp["id"], make_mp4(frames=4, size=16, hue=2))
        first = None
        for start in range(0, n_pairs, 1000):
            batch = [
                dict(key=f"p{i}", clip_a=a["id"], clip_b=b["id"], score=float(-i))
                for i in range(start, min(n_pairs, start + 1000))
            ]
            pairs = c.post(f"/api/agent/experiments/{exp['id']}/pairs", json={"pairs": batch})
            pairs.raise_for_status()
            first = first or pairs.json()["pairs"][0]["id"]
    return tokens, first, a["id"]


def _lease_ahead(path: Path, first: int, n_pairs: int) -> None:
    """Lease every pair to the client that will answer it, as `next` would have: the label
    run then measures answering a held pair, the path an annotator takes."""
    with sqlite3.connect(path) as conn:
        ids = dict(conn.execute("SELECT name, id FROM annotators").fetchall())
        rows = []
        for k in range(n_pairs):
            pair = first + k
            rows.append((ids[f"client-{(pair - first) % CLIENTS}"], pair))
        conn.executemany(
            "UPDATE leases SET annotator_id = ?, leased_at = 0, lease_expires = 1e12 "
            "WHERE pair_id = ?",
            rows,
        )
        conn.execute("UPDATE pairs SET status = 'leased'")


def _wrk(script: str, url: str, seconds: int) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
        f.write(script)
    out = subprocess.run(
        ["wrk", f"-t{CLIENTS}", f"-c{CLIENTS}", f"-d{seconds}s", "--latency", "-s", f.name, url],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    Path(f.name).unlink()
    m = re.search(r"RESULT ok=(\d+) other=(\d+) p50=(\d+) p99=(\d+)", out)
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    return dict(
        ok=int(m.group(1)),
        other=int(m.group(2)),
        p50_ms=int(m.group(3)) / 1000,
        p99_ms=int(m.group(4)) / 1000,
        rps=rps,
    )


def run(seconds: int) -> dict:
    if shutil.which("wrk") is None:
        sys.exit("wrk is not installed: apt-get install wrk")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        svc = Service(Path(tmp) / "labels").start()
        try:
            n_pairs = 2500 * seconds
            tokens, first, left = _seed(svc, n_pairs)
            _lease_ahead(Path(tmp) / "labels" / "ubp2.sqlite3", first, n_pairs)
            lua = LABEL_LUA % dict(
                tokens=",".join(f'"{t}"' for t in tokens),
                first_pair=first,
                n_pairs=n_pairs,
                left_clip=left,
                clients=CLIENTS,
            )
            results["labels"] = _wrk(lua, svc.url, seconds)
        finally:
            svc.stop()
        with sqlite3.connect(Path(tmp) / "labels" / "ubp2.sqlite3") as conn:
            rows = conn.execute("SELECT count(*) FROM labels").fetchone()[0]
            distinct = conn.execute(
                "SELECT count(DISTINCT annotator_id || ':' || submission_id) FROM labels"
            ).fetchone()[0]
        results["labels"].update(rows=rows, distinct=distinct)

        svc = Service(Path(tmp) / "next", env={"UBP2_LEASE_SECONDS": "0.001"}).start()
        try:
            tokens, _, _ = _seed(svc, 2000)
            lua = NEXT_LUA % dict(tokens=",".join(f'"{t}"' for t in tokens))
            results["next"] = _wrk(lua, svc.url, seconds)
        finally:
            svc.stop()
    return results


def report(results: dict, seconds: int) -> str:
    lab, nxt = results["labels"], results["next"]
    lost = lab["ok"] - lab["rows"]
    lines = [
        f"Machine: {platform.machine()}, 2 cores; one uvicorn worker (uvloop, httptools), SQLite "
        f"WAL; wrk with {CLIENTS} connections for {seconds} s each, on the same 2 cores.",
        "",
        "| route | req/s | p50 ms | p99 ms | 2xx | other | target |",
        "|---|---|---|---|---|---|---|",
        f"| POST /api/annotator/labels | {lab['rps']:.0f} | {lab['p50_ms']:.1f} | "
        f"{lab['p99_ms']:.1f} | {lab['ok']} | {lab['other']} | ≥ 1,000 req/s, p99 ≤ 50 ms |",
        f"| POST /api/annotator/next | {nxt['rps']:.0f} | {nxt['p50_ms']:.1f} | "
        f"{nxt['p99_ms']:.1f} | {nxt['ok']} | {nxt['other']} | ≥ 500 req/s |",
        "",
        f"After the label run: {lab['rows']} label rows for {lab['ok']} accepted answers "
        f"({lost} lost or extra), {lab['distinct']} distinct submissions (no duplicates: "
        f"{lab['distinct'] == lab['rows']}).",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=int, default=10)
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    results = run(args.seconds)
    text = report(results, args.seconds)
    print(text)
    if args.write_docs:
        write_section(
            "service_load",
            f"`.venv/bin/python benchmarks/service_load.py --seconds {args.seconds}`",
            text,
        )


if __name__ == "__main__":
    main()
