"""The one table printer of the benchmark scripts (pipelines/): aligned text for a terminal, or a Markdown table for the README.

    print_table(["approach", "frames/s", "vs dpr"], [["dpr", "41.2", "1.00x"], ["official", "12.0", "3.43x"]])

Cells are strings the caller has formatted (each column keeps its own precision); the first column is aligned
left, the others right.
"""

from __future__ import annotations

from collections.abc import Sequence


def format_table(headers: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool = False) -> str:
    rows = [[str(c) for c in r] for r in rows]
    if any(len(r) != len(headers) for r in rows):
        raise ValueError(f"every row needs {len(headers)} cells: {rows}")
    if markdown:
        out = ["| " + " | ".join(headers) + " |", "| --- |" + " ---: |" * (len(headers) - 1)]
        return "\n".join(out + ["| " + " | ".join(r) + " |" for r in rows])
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(headers), *(line(r) for r in rows)])


def print_table(headers: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool = False) -> None:
    print(format_table(headers, rows, markdown), flush=True)
