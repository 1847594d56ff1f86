"""Where a ResNet's feature-map cells lie in the view it was computed from.

A ResNet18 (conv1 7x7 stride 2 pad 3, maxpool 3x3 stride 2 pad 1, then three stride-2 stages, each padded to
keep its centres) maps an R x R view to F = ceil(R / 32) cells a side, and the receptive field of cell i is
centred on pixel 32 i of the view (on pixel i * stride for any stride): at the continuous coordinate
32 i + 0.5, not at (i + 0.5) R / F. At 112 px the 4 cells are centred at 0.5, 32.5, 64.5, 96.5 (not at 14, 42,
70, 98); at 224 px each of the 7 is half a cell (16 px) left of (i + 0.5) / 7. (tests/dpr_models/losses checks
this against the receptive fields of a real torchvision resnet18.)

Each cell's window is the stride-wide span around its centre, clipped to the view: the depth of a cell is
pooled over it, and PixPro's cell size (for its distance threshold) is the stride.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

ENCODER_STRIDE = 32


def feature_cells(resolution: int, stride: int = ENCODER_STRIDE) -> int:
    """F: cells a side of the feature map of an R x R view (ResNet18 rounds up: 112 -> 4, 224 -> 7)."""
    return -(-resolution // stride)


def cell_centres(resolution: int, stride: int = ENCODER_STRIDE) -> np.ndarray:
    """(F,) centres of the cells along one axis, in normalised view coordinates [0, 1]."""
    return (np.arange(feature_cells(resolution, stride)) * stride + 0.5) / resolution


@lru_cache(maxsize=32)
def cell_windows(resolution: int, stride: int = ENCODER_STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (F,): the span of each cell along one axis (stride wide around its centre, clipped to the
    view), in normalised view coordinates. Computed once per (resolution, stride): read-only arrays."""
    c = cell_centres(resolution, stride)
    half = stride / 2 / resolution
    lo, hi = np.clip(c - half, 0.0, 1.0), np.clip(c + half, 0.0, 1.0)
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def window_edges(start: int, length: int, resolution: int, flip: bool = False,
                 stride: int = ENCODER_STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """Integer source-pixel spans [lo, hi) of each cell of a crop [start, start + length) resized to `resolution`
    (and mirrored after, if `flip`: then cell j spans the mirror image of cell j's span, exactly), in the view's
    cell order; each at least one pixel wide."""
    a, b = _spans(int(length), resolution, bool(flip), stride)
    return start + a, start + b


@lru_cache(maxsize=4096)
def _spans(length: int, resolution: int, flip: bool, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """window_edges of a crop starting at 0 (cached: a frame has only so many crop lengths); read-only."""
    lo, hi = cell_windows(resolution, stride)
    a = np.floor(lo * length + 0.5).astype(np.int64)
    b = np.minimum(np.maximum(np.floor(hi * length + 0.5).astype(np.int64), a + 1), length)
    a = np.minimum(a, b - 1)
    if flip:
        a, b = length - b, length - a
    a.flags.writeable = b.flags.writeable = False
    return a, b


@lru_cache(maxsize=4096)
def window_corners(length: int, resolution: int, flip: bool = False, stride: int = ENCODER_STRIDE) -> np.ndarray:
    """(2F,) the window_edges of a crop starting at 0, lo then hi: the rows (or columns) of a summed-area table
    that every cell's corners lie on (cached; read-only)."""
    a = np.concatenate(_spans(int(length), resolution, bool(flip), stride))
    a.flags.writeable = False
    return a
