"""Errors training can stop with; each is a ValueError, so `dpr-train` prints it as one line and exits non-zero."""

from __future__ import annotations

import math
from pathlib import Path


class NonFinite(ValueError):
    """A loss, weight, action or observation is NaN or infinite: training stops (the message names where)."""


def check_finite_loss(value: float, where: str, last: Path) -> None:
    """Stop a run whose loss went NaN or infinite, naming where it happened and the checkpoint left intact."""
    if not math.isfinite(value):
        kept = f"{last} is intact" if last.exists() else "no checkpoint was saved"
        raise NonFinite(f"{where}: the train loss became {value}; stopped, {kept} (check the data for non-finite "
                        "values, or lower --lr)")
