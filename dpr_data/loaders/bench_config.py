"""The options of `dpr-data bench-loader` (loaders/doctor.py), apart so that the CLI builds its parser without
importing numpy, OpenCV or psutil."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tyro.conf import Positional


@dataclass(frozen=True)
class BenchLoader:
    """Measure a loader on a dpr-data output: samples/s, time to first batch, time per stage, peak RSS."""

    path: Positional[str]
    """A build-scannet output (kind pretrain) or a demos task folder OUT/<task> (kind bc): a folder or an
    fsspec URL."""
    kind: Literal["pretrain", "bc"] = "pretrain"
    """Which stream to measure."""
    split: str = "train"
    """Split to read."""
    workers: int = 2
    """DataLoader worker processes."""
    batch_size: int = 64
    """Samples per batch."""
    resolution: int = 224
    """Pretrain crop size."""
    batches: int = 20
    """Batches to time (at most one epoch); at least 2 (the first is timed apart)."""

    def __post_init__(self) -> None:
        for name, low in (("workers", 0), ("batch_size", 1), ("resolution", 32), ("batches", 2)):
            if getattr(self, name) < low:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(self, name)}")
