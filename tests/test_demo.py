"""`ubp2 demo` (the README's main command): service, agent and teacher start, the pages are
served, the agent registers its experiment and Ctrl-C stops every process."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import httpx

from tests.service_helpers import ROOT, free_port


def test_demo_starts_everything_and_stops_cleanly_on_ctrl_c(tmp_path):
    port = free_port()
    log = tmp_path / "demo.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "demo", "--data-dir", str(tmp_path / "demo"),
         "--port", str(port), "--task", "toy-reach", "--env-steps", "3000", "--teacher", "oracle"],
        cwd=ROOT, env=os.environ.copy(), stdout=log.open("wb"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        tokens = {}
        while time.monotonic() < deadline and len(tokens) < 2:
            text = log.read_text()
            tokens = dict(re.findall(r"(Annotator page|Dashboard):.*token: (\S+)", text))
            assert proc.poll() is None, text
            time.sleep(0.3)
        assert len(tokens) == 2, log.read_text()
        assert httpx.get(f"{url}/annotate").status_code == 200
        researcher = {"Authorization": f"Bearer {tokens['Dashboard']}"}
        while time.monotonic() < deadline:
            experiments = httpx.get(f"{url}/api/researcher/experiments", headers=researcher).json()
            if experiments:
                break
            time.sleep(0.5)
        assert experiments and experiments[0]["task"] == "toy-reach"
        me = httpx.get(
            f"{url}/api/annotator/me",
            headers={"Authorization": f"Bearer {tokens['Annotator page']}"},
        )
        assert me.status_code == 200 and me.json()["annotator"]["role"] == "annotator"
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
    assert code == 0, log.read_text()[-3000:]
    # everything it started is gone: the port is free again
    try:
        httpx.get(f"{url}/api/health", timeout=1)
        raise AssertionError("the service still answers after Ctrl-C")
    except httpx.HTTPError:
        pass
