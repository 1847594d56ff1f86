"""The pixel-level contrastive loss of DPR (and PixPro's positives as the special case without depth)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pixel_contrast(x: torch.Tensor, x_key: torch.Tensor, positive: torch.Tensor, tau: float = 0.06,
                   world_size: int = 1, exclude: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's pixel loss for one direction.

    x (B, C, N): online pixel projections of view 1; x_key (B, C, N): momentum projections of view 2;
    positive (B, N, N) bool; exclude (B, N, N) bool, optional: pairs that are neither positive nor negative (DPR:
    a pair where either cell has no valid depth, about which the depth says nothing), left out of the denominator.
    For each cell i with at least one positive:
        -log( sum_{j in P(i)} exp(cos(x_i, x'_j) / tau) / sum_{j not excluded} exp(cos(x_i, x'_j) / tau) )
    Returns (mean over those cells of the whole batch, fraction of cells that had positives); a batch
    without any positive gives a loss of 0 (with a gradient of 0). With world_size > 1 (inside DDP) the
    count of cells is all-reduced and the sum scaled by world_size, so that DDP's gradient average equals
    the loss over the global batch even when ranks have different numbers of cells with positives.
    """
    q = F.normalize(x, dim=1)
    k = F.normalize(x_key, dim=1)
    logits = torch.einsum("bci,bcj->bij", q, k) / tau  # (B, N, N)
    has = positive.any(-1)
    # rows without positives get a stand-in mask so no -inf (and no NaN gradient) arises; they are zeroed below
    safe = positive | ~has[..., None]
    pos = torch.logsumexp(logits.masked_fill(~safe, float("-inf")), -1)
    den = logits if exclude is None else logits.masked_fill(exclude & ~positive, float("-inf"))
    loss = torch.logsumexp(den, -1) - pos  # (B, N); inf-free where `has` (positives are never excluded)
    loss = torch.where(has, loss, torch.zeros_like(loss))
    n = has.sum().float()
    frac = has.float().mean()
    if world_size > 1:
        import torch.distributed as dist

        n = n.detach().clone()
        dist.all_reduce(n)
        return loss.sum() * world_size / n.clamp_min(1), frac
    return loss.sum() / n.clamp_min(1), frac


def symmetric_pixel_loss(x1, x2, k1, k2, mask12: torch.Tensor, tau: float = 0.06, world_size: int = 1,
                         exclude12: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Both directions, summed as in the paper (L_pix = L(1->2) + L(2->1)): view 1's online cells against view 2's
    momentum cells (mask12 (B, N1, N2), exclude12 the same shape or None) and back. Returns (loss, mean fraction
    of cells with positives)."""
    ex21 = None if exclude12 is None else exclude12.transpose(1, 2)
    l1, f1 = pixel_contrast(x1, k2, mask12, tau, world_size, exclude12)
    l2, f2 = pixel_contrast(x2, k1, mask12.transpose(1, 2), tau, world_size, ex21)
    return l1 + l2, (f1 + f2) / 2


TIED = ((0.3, 0.3), (0.5, 0.5), (0.7, 0.7))
GRID = tuple((t, td) for t in (0.3, 0.5, 0.7) for td in (0.3, 0.5, 0.7))


def dpr_pixel_loss(x1, x2, k1, k2, coords1, coords2, depth1=None, depth2=None, valid1=None, valid2=None, *,
                   thresholds=TIED, tau: float = 0.06, depth_norm: str = "minmax", max_depth: float = 10.0,
                   min_span: float = 1.0, world_size: int = 1, resolution: int | None = None,
                   depth_range: torch.Tensor | None = None):
    """The pixel loss averaged over threshold settings (T, T'). Without depth (depth1 None) it is PixPro's
    positives (A_image only, T alone). x*/k* (B, C, F, F); coords (B, 4); depth/valid (B, 1, F, F).
    Returns (loss, mean fraction of cells with positives, mean fraction of A_image's positive pairs that
    A_depth removed: 0 without depth; near 0 means the depth term changes nothing). With depth, a pair where
    either cell has no valid depth is neither positive nor negative (out of the denominator too). `resolution`:
    the views' size in px (default F * 32), which places the cells; `depth_range` (B, 2): each frame's valid
    depth range, for minmax normalisation (masks.normalise_depth)."""
    from .masks import depth_mask, image_mask, normalise_depth

    f = x1.shape[-1]
    flat = [t.flatten(2) for t in (x1, x2, k1, k2)]
    if depth1 is not None:
        d1, d2 = normalise_depth(depth1, depth2, valid1, valid2, depth_norm, max_depth, min_span, depth_range)
        unknown = ~(valid1.flatten(1)[:, :, None] & valid2.flatten(1)[:, None, :])  # (B, N, N)
    losses, fracs, pruned = [], [], []
    for t, td in thresholds:
        mask = image_mask(coords1, coords2, f, t, resolution)
        if depth1 is not None:
            both = mask & depth_mask(d1, d2, valid1, valid2, td)
            n_img = mask.sum()  # no image positives at this T: nothing to prune
            pruned.append(torch.where(n_img > 0, 1.0 - both.sum() / n_img.clamp_min(1), torch.zeros(())))
            mask = both
        loss, frac = symmetric_pixel_loss(*flat, mask, tau, world_size, unknown if depth1 is not None else None)
        losses.append(loss)
        fracs.append(frac)
    pruned_mean = torch.stack(pruned).mean() if pruned else torch.zeros(())
    return torch.stack(losses).mean(), torch.stack(fracs).mean(), pruned_mean
