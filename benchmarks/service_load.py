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
THREADS = 2

# wrk runs THREADS threads of CLIENTS / THREADS connections each; each request signs in as
# the next of that thread's annotators, in turn (one Lua state per wrk thread).
LABEL_LUA = r"""
local tokens = {%(tokens)s}
local first_pair = %(first_pair)d
local n_pairs = %(n_pairs)d
local left_clip = %(left_clip)d
local per_thread = %(per_thread)d
local threads = {}
function setup(thread)
  table.insert(threads, thread)
  thread:set("id", #threads)
end
function init(args)
  sent = 0
  ok = 0
  other = 0
  wrk.headers["Content-Type"] = "application/json"
end
function request()
  -- annotator k (0-based) answers pairs k, k + CLIENTS, k + 2 CLIENTS, ...: each pair once
  local k = (id - 1) * per_thread + (sent %% per_thread)
  local round = math.floor(sent / per_thread)
  local pair = first_pair + (k + %(clients)d * round) %% n_pairs
  local body = string.format(
    '{"submission_id":"t%%d-%%d","pair_id":%%d,"choice":"left","left_clip_id":%%d,"answer_ms":1000}',
    k, round, pair, left_clip)
  sent = sent + 1
  local headers = {["Authorization"] = "Bearer " .. tokens[k + 1],
                   ["Content-Type"] = "application/json"}
  return wrk.format("POST", "/api/annotator/labels", headers, body)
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
local per_thread = %(per_thread)d
local threads = {}
function setup(thread)
  table.insert(threads, thread)
  thread:set("id", #threads)
end
function init(args)
  sent = 0
  ok = 0
  other = 0
end
function request()
  local k = (id - 1) * per_thread + (sent %% per_thread)
  sent = sent + 1
  local headers = {["Authorization"] = "Bearer " .. tokens[k + 1],
                   ["Content-Type"] = "application/json"}
  return wrk.format("POST", "/api/annotator/next", headers, "{}")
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


PACE_LUA = r"""
function delay()
  return %(delay_ms)d
end
"""


def _wrk(script: str, url: str, seconds: int) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
        f.write(script)
    out = subprocess.run(
        ["wrk", f"-t{THREADS}", f"-c{CLIENTS}", f"-d{seconds}s", "--latency", "-s", f.name, url],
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


def _label_run(root: Path, seconds: int, delay_ms: int) -> dict:
    svc = Service(root).start()
    try:
        n_pairs = 2500 * seconds
        tokens, first, left = _seed(svc, n_pairs)
        _lease_ahead(root / "ubp2.sqlite3", first, n_pairs)
        lua = LABEL_LUA % dict(
            tokens=",".join(f'"{t}"' for t in tokens),
            first_pair=first,
            n_pairs=n_pairs,
            left_clip=left,
            clients=CLIENTS,
            per_thread=CLIENTS // THREADS,
        )
        result = _wrk(lua + PACE_LUA % dict(delay_ms=delay_ms), svc.url, seconds)
    finally:
        svc.stop()
    with sqlite3.connect(root / "ubp2.sqlite3") as conn:
        rows = conn.execute("SELECT count(*) FROM labels").fetchone()[0]
        distinct = conn.execute(
            "SELECT count(DISTINCT annotator_id || ':' || submission_id) FROM labels"
        ).fetchone()[0]
    result.update(rows=rows, distinct=distinct)
    return result


def _next_run(root: Path, seconds: int, delay_ms: int) -> dict:
    svc = Service(root, env={"UBP2_LEASE_SECONDS": "0.001"}).start()
    try:
        tokens, _, _ = _seed(svc, 2000)
        lua = NEXT_LUA % dict(
            tokens=",".join(f'"{t}"' for t in tokens), per_thread=CLIENTS // THREADS
        )
        return _wrk(lua + PACE_LUA % dict(delay_ms=delay_ms), svc.url, seconds)
    finally:
        svc.stop()


def run(seconds: int) -> dict:
    if shutil.which("wrk") is None:
        sys.exit("wrk is not installed: apt-get install wrk")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        return {
            "labels, as fast as it goes": _label_run(root / "l0", seconds, 0),
            "labels, 32 clients pacing 1,000 req/s": _label_run(root / "l1", seconds, 21),
            "next, as fast as it goes": _next_run(root / "n0", seconds, 0),
            "next, 32 clients pacing 500 req/s": _next_run(root / "n1", seconds, 56),
        }


def report(results: dict, seconds: int) -> str:
    lines = [
        f"Machine: {platform.machine()}, 2 cores; one uvicorn worker (uvloop, httptools), SQLite "
        f"WAL; wrk with {CLIENTS} connections ({THREADS} threads) for {seconds} s per run, on the "
        "same 2 cores; each connection's requests sign in as different annotators in turn. "
        "'As fast as it goes': each connection sends its next request when the answer arrives "
        "(the server saturated, so latency is mostly queueing). 'Pacing': each connection waits "
        "a fixed think time after each answer, so the offered load is about the target rate.",
        "",
        "| run | req/s | p50 ms | p99 ms | 2xx | other |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name} | {r['rps']:.0f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['ok']} | "
            f"{r['other']} |"
        )
    lines.append("")
    for name, r in results.items():
        if "rows" not in r:
            continue
        extra = r["rows"] - r["ok"]
        lines.append(
            f"- {name}: {r['rows']} label rows for {r['ok']} answers wrk counted as accepted; "
            f"the {extra} more were in flight when wrk stopped (at most one per connection: "
            f"{extra <= CLIENTS}); {r['distinct']} distinct submissions (no duplicate: "
            f"{r['distinct'] == r['rows']})."
        )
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
