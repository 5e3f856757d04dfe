"""docs/api.md lists every route as the app has it."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_api_doc_route_table_is_current():
    done = subprocess.run(
        [sys.executable, "scripts/api_doc.py", "--check"], cwd=ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
