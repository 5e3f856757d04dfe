"""Write a benchmark's results into its marked section of docs/benchmarks.md."""

from __future__ import annotations

from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def write_section(name: str, command: str, text: str) -> None:
    """Replace what lies between `<!-- NAME:begin -->` and `<!-- NAME:end -->`."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    head, rest = DOC.read_text().split(begin)
    _, tail = rest.split(end)
    DOC.write_text(f"{head}{begin}\n{command}\n\n{text}\n{end}{tail}")
