"""Write the route table of docs/api.md from the app itself (`--check`: fail if it is stale).

.venv/bin/python scripts/api_doc.py [--check]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backend.app import create_app  # noqa: E402
from backend.routes_table import operations  # noqa: E402
from backend.settings import ServiceSettings  # noqa: E402

DOC = ROOT / "docs" / "api.md"
BEGIN, END = "<!-- routes:begin -->", "<!-- routes:end -->"


def _body(route) -> str:
    body = route.dependant.body_params
    if not body:
        return ""
    names = []
    for field in body:
        annotation = getattr(field.field_info, "annotation", None) or field.type_
        names.append(getattr(annotation, "__name__", str(annotation)))
    return ", ".join(f"`{n}`" for n in names)


def _response(route) -> str:
    model = route.response_model
    if model is None:
        return ""
    name = str(model).replace("backend.schemas.", "")
    if isinstance(model, type):
        name = model.__name__
    return f"`{name}`"


def table() -> str:
    app = create_app(ServiceSettings(data_dir="/tmp/ubp2-api-doc"))
    rows = ["| method | path | who | what | body | answer |", "|---|---|---|---|---|---|"]
    for op in operations(app):
        if not op.route.include_in_schema:
            continue
        who = (
            ", ".join(op.roles)
            if op.roles
            else "anyone"
            if "clips" not in op.path
            else "signed URL"
        )
        what = op.summary.replace("|", "\\|")
        rows.append(
            f"| {op.method} | `{op.path}` | {who} | {what} | {_body(op.route)} | "
            f"{_response(op.route)} |"
        )
    return "\n".join(rows)


def render(text: str) -> str:
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{table()}\n{END}{tail}"


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    current = DOC.read_text()
    wanted = render(current)
    if args.check:
        if current != wanted:
            print("docs/api.md is out of date: run scripts/api_doc.py", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(wanted)
    return 0


if __name__ == "__main__":
    sys.exit(main())
