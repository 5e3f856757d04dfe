"""Write a benchmark's results into its marked section of docs/benchmarks.md."""

from __future__ import annotations

from pathlib import Path

from agent.bench.report import write_docs_section

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def write_section(name: str, command: str, text: str) -> None:
    """Replace what lies between `<!-- NAME:begin -->` and `<!-- NAME:end -->`."""
    write_docs_section(DOC, command, text, name)
