"""Which cell j of view 2 is a positive of cell i of view 1: A = A_image x A_depth.

A_image (PixPro): the distance between the cells' centres in source coordinates, divided by the larger cell
diagonal of the two views, is <= T. A_depth (DPR): the cells' normalised depths differ by <= T', and both
cells have valid depth. Cells are numbered row-major over the F x F feature map.
"""

from __future__ import annotations

from typing import Literal

import torch


def cell_centres(coords: torch.Tensor, f: int) -> torch.Tensor:
    """coords (B, 4) boxes (x0, y0, x1, y1) in normalised source coordinates (x0 > x1 for a flipped view)
    -> (B, F*F, 2) centres (x, y) of the F x F cells, row-major."""
    x0, y0, x1, y1 = coords.unbind(1)
    steps = (torch.arange(f, device=coords.device, dtype=coords.dtype) + 0.5) / f
    xs = x0[:, None] + steps[None] * (x1 - x0)[:, None]  # (B, F): a flipped box runs right to left
    ys = y0[:, None] + steps[None] * (y1 - y0)[:, None]
    return torch.stack([xs[:, None, :].expand(-1, f, -1), ys[:, :, None].expand(-1, -1, f)], -1).reshape(-1, f * f, 2)


def cell_diagonal(coords: torch.Tensor, f: int) -> torch.Tensor:
    """(B,) the diagonal of one cell of each box."""
    return torch.hypot((coords[:, 2] - coords[:, 0]) / f, (coords[:, 3] - coords[:, 1]) / f)


def image_mask(coords1: torch.Tensor, coords2: torch.Tensor, f: int, t: float) -> torch.Tensor:
    """(B, N, N) bool, N = F*F: PixPro's A_image with threshold T."""
    c1, c2 = cell_centres(coords1, f), cell_centres(coords2, f)
    dist = torch.cdist(c1, c2)
    diag = torch.maximum(cell_diagonal(coords1, f), cell_diagonal(coords2, f))
    return dist / diag[:, None, None] <= t


def normalise_depth(depth1: torch.Tensor, depth2: torch.Tensor, valid1: torch.Tensor, valid2: torch.Tensor,
                    mode: Literal["max", "minmax"] = "minmax", max_depth: float = 10.0,
                    min_span: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 1, F, F) metres of both views -> (B, N) each, in [0, 1].

    "minmax" (default): per frame, over the valid cells of both views together (both views share one scale), so
    T' is a share of the frame's depth range, but over at least `min_span` metres (default 1 m): on a flat wall
    or table top the cells' depths differ by sensor noise, which a bare min-max would stretch to [0, 1] and
    prune positives at random. "max": divide by a fixed `max_depth` (10 m: the range of ScanNet's sensor), so T'
    is in metres / 10."""
    d1, d2 = depth1.flatten(1), depth2.flatten(1)
    if mode == "max":
        return (d1 / max_depth).clamp(0, 1), (d2 / max_depth).clamp(0, 1)
    v1, v2 = valid1.flatten(1), valid2.flatten(1)
    both, vb = torch.cat([d1, d2], 1), torch.cat([v1, v2], 1)
    lo = torch.where(vb, both, torch.full_like(both, float("inf"))).amin(1, keepdim=True)
    hi = torch.where(vb, both, torch.full_like(both, float("-inf"))).amax(1, keepdim=True)
    lo = torch.where(torch.isfinite(lo), lo, torch.zeros_like(lo))
    span = (hi - lo).clamp_min(max(min_span, 1e-6))
    return ((d1 - lo) / span).clamp(0, 1), ((d2 - lo) / span).clamp(0, 1)


def depth_mask(d1: torch.Tensor, d2: torch.Tensor, valid1: torch.Tensor, valid2: torch.Tensor, t: float) -> torch.Tensor:
    """(B, N) normalised depths and validities -> (B, N, N) bool A_depth: |d1_i - d2_j| <= T' and both valid."""
    close = (d1[:, :, None] - d2[:, None, :]).abs() <= t
    return close & valid1.flatten(1)[:, :, None] & valid2.flatten(1)[:, None, :]
