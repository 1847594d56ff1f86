"""The pixel loss against a direct loop, its gradient behaviour, and that it falls when optimised."""

import math

import pytest
import torch

from dpr_models.losses.instance import symmetric_byol_loss
from dpr_models.losses.pixel import TIED, dpr_pixel_loss, pixel_contrast


def loop_loss(x, k, pos, tau):
    total, n = 0.0, 0
    B, C, N = x.shape
    M = k.shape[2]
    for b in range(B):
        for i in range(N):
            js = [j for j in range(M) if pos[b, i, j]]
            if not js:
                continue
            cos = [float(torch.nn.functional.cosine_similarity(x[b, :, i], k[b, :, j], dim=0)) for j in range(M)]
            num = sum(math.exp(cos[j] / tau) for j in js)
            den = sum(math.exp(c / tau) for c in cos)
            total += -math.log(num / den)
            n += 1
    return total / n


def test_equals_a_direct_loop():
    g = torch.Generator().manual_seed(0)
    x, k = torch.randn(2, 8, 9, generator=g, dtype=torch.float64), torch.randn(2, 8, 9, generator=g, dtype=torch.float64)
    pos = torch.rand(2, 9, 9, generator=g) < 0.3
    pos[1, 4] = False  # a cell without positives is left out
    loss, frac = pixel_contrast(x, k, pos, tau=0.06)
    assert abs(float(loss) - loop_loss(x, k, pos, 0.06)) < 1e-9
    assert float(frac) == float(pos.any(-1).float().mean())


def test_no_positives_is_zero_with_zero_gradient():
    x = torch.randn(1, 4, 5, requires_grad=True)
    loss, frac = pixel_contrast(x, torch.randn(1, 4, 5), torch.zeros(1, 5, 5, dtype=torch.bool))
    loss.backward()
    assert float(loss) == 0 and float(frac) == 0 and torch.all(x.grad == 0)


def test_dpr_loss_falls_over_a_few_steps_on_a_fixed_batch():
    torch.manual_seed(0)
    B, C, f = 4, 16, 4
    x1, x2 = torch.randn(B, C, f, f, requires_grad=True), torch.randn(B, C, f, f, requires_grad=True)
    k1, k2 = torch.randn(B, C, f, f), torch.randn(B, C, f, f)
    coords1 = torch.tensor([[0.1, 0.1, 0.7, 0.7]] * B)
    coords2 = torch.tensor([[0.3, 0.2, 0.9, 0.8]] * B)
    depth = torch.rand(B, 1, f, f) * 4 + 0.5
    valid = torch.ones(B, 1, f, f, dtype=torch.bool)
    opt = torch.optim.SGD([x1, x2], lr=5.0)
    losses = []
    for _ in range(40):
        loss, frac, _ = dpr_pixel_loss(x1, x2, k1, k2, coords1, coords2, depth, depth, valid, valid, thresholds=TIED)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert 0 < float(frac) < 1 and losses[-1] < 0.5 * losses[0]


def test_byol_loss_is_zero_for_aligned_and_four_for_opposite():
    z = torch.randn(3, 8)
    assert torch.allclose(symmetric_byol_loss(z, z, z, z), torch.tensor(0.0), atol=1e-6)
    assert torch.allclose(symmetric_byol_loss(-z, -z, z, z), torch.tensor(4.0), atol=1e-6)


def test_settings_are_averaged_and_the_depth_mask_prunes_what_it_should():
    from dpr_models.losses.masks import depth_mask, image_mask, normalise_depth
    from dpr_models.losses.pixel import GRID, symmetric_pixel_loss

    torch.manual_seed(1)
    B, C, f = 3, 8, 4
    x1, x2, k1, k2 = (torch.randn(B, C, f, f) for _ in range(4))
    coords1 = torch.tensor([[0.0, 0.0, 0.8, 0.8]] * B)
    coords2 = torch.tensor([[0.2, 0.1, 1.0, 0.9]] * B)
    depth = torch.ones(B, 1, f, f)
    depth[..., 2:] = 4.0  # a depth step down the middle of both views
    valid = torch.ones(B, 1, f, f, dtype=torch.bool)
    for settings in (TIED, GRID):
        loss, frac, pruned = dpr_pixel_loss(x1, x2, k1, k2, coords1, coords2, depth, depth, valid, valid,
                                            thresholds=settings)
        d1, d2 = normalise_depth(depth, depth, valid, valid)  # minmax: the step spans the whole range
        ref, removed = [], []
        for t, td in settings:
            img = image_mask(coords1, coords2, f, t)
            both = img & depth_mask(d1, d2, valid, valid, td)
            ref.append(symmetric_pixel_loss(*(v.flatten(2) for v in (x1, x2, k1, k2)), both)[0])
            removed.append(1 - both.sum() / img.sum() if img.sum() else torch.tensor(0.0))
        assert float(loss) == pytest.approx(float(torch.stack(ref).mean()), rel=1e-6)
        assert float(pruned) == pytest.approx(float(torch.stack(removed).mean()), rel=1e-6) and 0 < float(pruned) < 1
    assert float(dpr_pixel_loss(x1, x2, k1, k2, coords1, coords2, thresholds=TIED)[2]) == 0  # pixpro: no depth


def _batch(B=2, C=8, f=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x1, x2, k1, k2 = (torch.randn(B, C, f, f, generator=g, dtype=torch.float64) for _ in range(4))
    coords1 = torch.tensor([[0.0, 0.0, 0.8, 0.8]] * B, dtype=torch.float64)
    coords2 = torch.tensor([[0.2, 0.1, 1.0, 0.9]] * B, dtype=torch.float64)
    return x1, x2, k1, k2, coords1, coords2


def test_pairs_without_valid_depth_are_neither_positive_nor_negative():
    """Changing the momentum features of view 2's invalid-depth cells (their logits) leaves the loss unchanged:
    those pairs are out of the denominator, not negatives; against a direct loop as well."""
    from dpr_models.losses.masks import depth_mask, image_mask, normalise_depth

    x1, x2, k1, k2, c1, c2 = _batch()
    B, _, f, _ = x1.shape
    depth = torch.rand(B, 1, f, f, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 3 + 1
    v1 = torch.ones(B, 1, f, f, dtype=torch.bool)
    v2 = v1.clone()
    v2[:, :, 0, :2] = False  # two cells of view 2 without depth
    before, _, _ = dpr_pixel_loss(x1, x2, k1, k2, c1, c2, depth, depth, v1, v2, thresholds=TIED)
    k2b = k2.clone()
    k2b[:, :, 0, :2] = torch.randn(B, k2.shape[1], 2, dtype=torch.float64) * 10
    after, _, _ = dpr_pixel_loss(x1, x2, k1, k2b, c1, c2, depth, depth, v1, v2, thresholds=TIED)
    assert float(after) == pytest.approx(float(before), rel=1e-12)
    # one direction against the loop: the denominator runs over valid-depth cells of view 2 only
    d1, d2 = normalise_depth(depth, depth, v1, v2)
    pos = image_mask(c1, c2, f, 0.7) & depth_mask(d1, d2, v1, v2, 0.7)
    keep = v2.flatten(1)[:, None, :].expand(-1, f * f, -1)
    got, _ = pixel_contrast(x1.flatten(2), k2.flatten(2), pos, exclude=~keep)
    want = []
    for b in range(B):
        cols = [j for j in range(f * f) if keep[b, 0, j]]
        sub = loop_loss(x1.flatten(2)[b:b + 1], k2.flatten(2)[b:b + 1, :, cols], pos[b:b + 1][:, :, cols], 0.06)
        want.append((sub, int(pos[b].any(-1).sum())))
    total = sum(v * n for v, n in want) / sum(n for _, n in want)
    assert float(got) == pytest.approx(total, rel=1e-9)


def test_a_flat_surface_is_not_pruned_at_random_and_the_directions_are_summed():
    from dpr_models.losses.pixel import symmetric_pixel_loss

    x1, x2, k1, k2, c1, c2 = _batch(seed=5)
    B, _, f, _ = x1.shape
    wall = 2.0 + 0.01 * torch.randn(B, 1, f, f, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    valid = torch.ones(B, 1, f, f, dtype=torch.bool)
    _, _, pruned = dpr_pixel_loss(x1, x2, k1, k2, c1, c2, wall, wall, valid, valid, thresholds=TIED)
    _, _, noisy = dpr_pixel_loss(x1, x2, k1, k2, c1, c2, wall, wall, valid, valid, thresholds=TIED, min_span=0)
    assert float(pruned) == 0 and float(noisy) > 0.05  # a bare min-max stretches 2 cm of noise to the whole range
    mask = torch.rand(B, f * f, f * f, generator=torch.Generator().manual_seed(1)) < 0.3
    flat = [v.flatten(2) for v in (x1, x2, k1, k2)]
    both, _ = symmetric_pixel_loss(*flat, mask)
    one = pixel_contrast(flat[0], flat[3], mask)[0] + pixel_contrast(flat[1], flat[2], mask.transpose(1, 2))[0]
    assert float(both) == pytest.approx(float(one), rel=1e-12)
