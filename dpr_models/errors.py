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


def check_finite_weights(module, where: str, last: Path) -> None:
    """Stop before saving weights that went NaN or infinite (a finite loss whose gradients overflowed leaves them
    so after its update): the checkpoint `last` points at stays the one a --resume continues from."""
    import torch

    with torch.no_grad():
        bad = [name for name, p in module.named_parameters() if not bool(torch.isfinite(p).all())]
    if bad:
        kept = f"{last} is intact" if last.exists() else "no checkpoint was saved"
        more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
        raise NonFinite(f"{where}: the weights became non-finite ({bad[0]}{more}); stopped before saving them, "
                        f"{kept} (check the data for non-finite values, or lower --lr)")
