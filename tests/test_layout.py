"""The dependency direction of docs/architecture.md, checked on the source."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_BACKEND = {"agent", "torch", "mujoco", "metaworld", "gymnasium"}


def _imported_top_level_modules(package: Path) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in package.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split(".")[0], set()).add(str(path.relative_to(ROOT)))
    return found


def test_backend_never_imports_agent_torch_or_mujoco():
    imported = _imported_top_level_modules(ROOT / "backend")
    offenders = {m: files for m, files in imported.items() if m in FORBIDDEN_IN_BACKEND}
    assert offenders == {}


def _heavy_modules_loaded_by(statement: str, candidates: set[str]) -> list[str]:
    names = sorted(candidates)
    code = f"import sys; {statement}; print(','.join(m for m in {names!r} if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return [m for m in done.stdout.strip().split(",") if m]


def test_the_service_loads_no_heavy_module():
    statement = "from backend.app import create_app; create_app(); import backend.__main__"
    assert _heavy_modules_loaded_by(statement, FORBIDDEN_IN_BACKEND) == []


def test_cli_imports_nothing_heavy_until_a_command_needs_it():
    assert _heavy_modules_loaded_by("import agent.cli", {"torch", "mujoco", "metaworld"}) == []
