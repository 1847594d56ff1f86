"""Pri3D's view-invariant 2D-2D contrast (Hou et al., ICCV 2021): PointInfoNCE over matched feature cells."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def matched_features(x1: torch.Tensor, x2: torch.Tensor, cell_match: torch.Tensor, max_matches: int,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """x1, x2 (B, C, F, F) features of two views; cell_match (B, N) the view-2 cell of each view-1 cell (-1: none)
    -> (q (M, C), k (M, C)) the features of the matched cells of the whole batch, at most `max_matches` of them
    (a random subset, as Pri3D samples its positive pairs)."""
    b, c = x1.shape[:2]
    f1, f2 = x1.flatten(2), x2.flatten(2)  # (B, C, N)
    bi, ci = torch.nonzero(cell_match >= 0, as_tuple=True)
    if len(bi) > max_matches:
        keep = torch.randperm(len(bi), generator=generator, device="cpu")[:max_matches].to(bi.device)
        bi, ci = bi[keep], ci[keep]
    cj = cell_match[bi, ci]
    return f1[bi, :, ci], f2[bi, :, cj]


def point_info_nce(q: torch.Tensor, k: torch.Tensor, tau: float = 0.4) -> torch.Tensor:
    """PointContrast's PointInfoNCE: match m of view 1 against every match's view-2 feature, its own the positive:
    cross-entropy of the (M, M) cosine logits / tau with the diagonal as labels. 0 (with a zero gradient) when
    the batch has no match."""
    if len(q) == 0:
        return (q.sum() + k.sum()) * 0.0
    logits = F.normalize(q, dim=1) @ F.normalize(k, dim=1).T / tau
    return F.cross_entropy(logits, torch.arange(len(q), device=q.device))
