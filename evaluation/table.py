"""The one markdown table writer: the evidence, the sweeps, the demo and the benchmarks print
their tables through it (``bench/`` scripts import it from here, the lowest layer all of them
reach)."""
from __future__ import annotations


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """``headers`` and ``rows`` (cells already text) as a markdown table, without a last newline."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)
