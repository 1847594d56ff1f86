"""Which cell j of view 2 is a positive of cell i of view 1: A = A_image x A_depth.

A_image (PixPro): the distance between the cells' centres in source coordinates, divided by the larger cell
diagonal of the two views, is <= T. A cell is where the encoder's cell is: centred on view pixel 32 i, 32 view
pixels wide (dpr_data.loaders.cells), not the F-th part of the view PixPro's code assumes (exact at 224 px
but for a uniform half-cell shift; at 112 px the 4 cells cover 128 px). A_depth (DPR): the cells' normalised depths differ by <= T', and both
cells have valid depth. Cells are numbered row-major over the F x F feature map.
"""

from __future__ import annotations

from typing import Literal

import torch


def cell_centres(coords: torch.Tensor, f: int, resolution: int | None = None) -> torch.Tensor:
    """coords (B, 4) boxes (x0, y0, x1, y1) in normalised source coordinates (x0 > x1 for a flipped view) of views
    of `resolution` px (default F * 32) -> (B, F*F, 2) centres (x, y) of the F x F cells, row-major, in source
    coordinates: where the encoder's cells are (dpr_data.loaders.cells: view pixel 32 i + 0.5)."""
    from dpr_data.loaders.cells import ENCODER_STRIDE
    from dpr_data.loaders.cells import cell_centres as view_centres

    x0, y0, x1, y1 = coords.unbind(1)
    steps = torch.as_tensor(view_centres(resolution or f * ENCODER_STRIDE), dtype=coords.dtype, device=coords.device)
    if len(steps) != f:
        raise ValueError(f"a {f}x{f} feature map does not come from {resolution} px views")
    xs = x0[:, None] + steps[None] * (x1 - x0)[:, None]  # (B, F): a flipped box runs right to left
    ys = y0[:, None] + steps[None] * (y1 - y0)[:, None]
    return torch.stack([xs[:, None, :].expand(-1, f, -1), ys[:, :, None].expand(-1, -1, f)], -1).reshape(-1, f * f, 2)


def cell_diagonal(coords: torch.Tensor, f: int, resolution: int | None = None) -> torch.Tensor:
    """(B,) the diagonal of one cell (the encoder's stride: 32 view pixels) of each box, in source coordinates."""
    from dpr_data.loaders.cells import ENCODER_STRIDE

    share = ENCODER_STRIDE / (resolution or f * ENCODER_STRIDE)
    return torch.hypot((coords[:, 2] - coords[:, 0]) * share, (coords[:, 3] - coords[:, 1]) * share)


def image_mask(coords1: torch.Tensor, coords2: torch.Tensor, f: int, t: float,
               resolution: int | None = None) -> torch.Tensor:
    """(B, N, N) bool, N = F*F: PixPro's A_image with threshold T (views of `resolution` px, default F * 32)."""
    c1, c2 = cell_centres(coords1, f, resolution), cell_centres(coords2, f, resolution)
    dist = torch.cdist(c1, c2)
    diag = torch.maximum(cell_diagonal(coords1, f, resolution), cell_diagonal(coords2, f, resolution))
    return dist / diag[:, None, None] <= t


def normalise_depth(depth1: torch.Tensor, depth2: torch.Tensor, valid1: torch.Tensor, valid2: torch.Tensor,
                    mode: Literal["max", "minmax"] = "minmax", max_depth: float = 10.0,
                    min_span: float = 1.0, depth_range: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 1, F, F) metres of both views -> (B, N) each, in [0, 1].

    "minmax" (default): per frame, over the whole frame's valid depth (`depth_range` (B, 2): least and greatest,
    what the pretrain loader carries; without it, over the valid cells of both views), so T' is a share of the
    frame's depth range, but over at least `min_span` metres (default 1 m): on a flat wall or table top the
    depths differ by sensor noise, which a bare min-max would stretch to [0, 1] and prune positives at random.
    "max": divide by a fixed `max_depth` (10 m: the range of ScanNet's sensor), so T' is in metres / 10."""
    d1, d2 = depth1.flatten(1), depth2.flatten(1)
    if mode == "max":
        return (d1 / max_depth).clamp(0, 1), (d2 / max_depth).clamp(0, 1)
    if depth_range is not None:
        lo, hi = depth_range[:, :1].to(d1), depth_range[:, 1:].to(d1)
    else:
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
