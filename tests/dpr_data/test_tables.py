"""dpr_data/tables.py: the benchmark scripts' one table printer."""

from __future__ import annotations

import pytest

from dpr_data.tables import format_table


def test_columns_align_and_markdown_has_one_row_per_row():
    text = format_table(["approach", "frames/s"], [["dpr", "41.2"], ["official reader", "9.0"]])
    lines = text.splitlines()
    assert lines == ["approach         frames/s", "dpr                  41.2", "official reader       9.0"]
    md = format_table(["a", "b"], [["x", "1"]], markdown=True).splitlines()
    assert md == ["| a | b |", "| --- | ---: |", "| x | 1 |"]
    with pytest.raises(ValueError, match="every row needs 2 cells"):
        format_table(["a", "b"], [["x"]])
