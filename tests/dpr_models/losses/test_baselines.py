"""MoCo v2's and PixPro's losses against direct small computations."""

import math

import pytest
import torch
import torch.nn.functional as F

from dpr_models.losses.moco import KeyQueue, moco_infonce
from dpr_models.losses.pixpro import PixelPropagation, consistency, pixpro_loss


def test_moco_infonce_is_the_cross_entropy_of_the_positive_against_the_queue():
    g = torch.Generator().manual_seed(0)
    q, k, queue = torch.randn(3, 5, generator=g), torch.randn(3, 5, generator=g), torch.randn(7, 5, generator=g)
    tau = 0.2
    want = 0.0
    for b in range(3):
        qb = q[b] / q[b].norm()
        pos = math.exp(float(qb @ (k[b] / k[b].norm())) / tau)
        neg = sum(math.exp(float(qb @ (queue[j] / queue[j].norm())) / tau) for j in range(7))
        want += -math.log(pos / (pos + neg)) / 3
    assert float(moco_infonce(q, k, queue, tau)) == pytest.approx(want, rel=1e-5)


def test_the_key_queue_is_a_fifo_that_wraps():
    queue = KeyQueue(5, 2)
    first = F.normalize(torch.tensor([[1.0, 0], [0, 1], [1, 1]]), dim=1)
    queue.push(first)
    assert torch.allclose(queue.keys[:3], first) and int(queue.ptr) == 3
    second = F.normalize(torch.tensor([[2.0, 1], [1, 2], [3, 1]]), dim=1)
    queue.push(second * 4)  # normalised on the way in
    assert torch.allclose(queue.keys[3:], second[:2]) and torch.allclose(queue.keys[0], second[2])
    assert int(queue.ptr) == 1
    queue.push(torch.randn(9, 2))  # more than the queue holds: the newest 5
    assert int(queue.ptr) == 0 and torch.allclose(queue.keys.norm(dim=1), torch.ones(5))


def test_pixel_propagation_is_the_similarity_weighted_sum_of_transformed_cells():
    torch.manual_seed(0)
    ppm = PixelPropagation(4, gamma=2.0)
    x = torch.randn(2, 4, 2, 3)
    y = ppm(x)
    xn = F.normalize(x.flatten(2), dim=1)
    value = F.normalize(ppm.transform(x).flatten(2), dim=1)
    for b in range(2):
        for i in range(6):
            want = sum(max(float(xn[b, :, i] @ xn[b, :, j]), 0.0) ** 2 * value[b, :, j] for j in range(6))
            assert torch.allclose(y.flatten(2)[b, :, i], want, atol=1e-5)


def test_pixpro_consistency_is_minus_twice_the_mean_cosine_over_positive_pairs_per_image():
    torch.manual_seed(1)
    y, k = torch.randn(2, 3, 4), torch.randn(2, 3, 4)
    pos = torch.zeros(2, 4, 4, dtype=torch.bool)
    pos[0, 0, 1] = pos[0, 2, 3] = True  # image 1 has no positive pair: it adds 0
    want = -2 * (F.cosine_similarity(y[0, :, 0], k[0, :, 1], 0) + F.cosine_similarity(y[0, :, 2], k[0, :, 3], 0)) / 2
    assert torch.allclose(consistency(y, k, pos), want / 2, atol=1e-5)
    both = pixpro_loss(y.view(2, 3, 2, 2), y.view(2, 3, 2, 2), k.view(2, 3, 2, 2), k.view(2, 3, 2, 2), pos)
    assert torch.allclose(both, consistency(y, k, pos) + consistency(y, k, pos.transpose(1, 2)), atol=1e-6)
    y_leaf, k_leaf = y.clone().requires_grad_(True), k.clone().requires_grad_(True)
    consistency(y_leaf, k_leaf, pos).backward()
    assert y_leaf.grad.any() and k_leaf.grad is None  # the momentum side is a target, not trained


def test_pri3d_point_info_nce_over_the_matched_cells_of_the_batch():
    from dpr_models.losses.pri3d import matched_features, point_info_nce

    torch.manual_seed(2)
    x1, x2 = torch.randn(2, 3, 2, 2), torch.randn(2, 3, 2, 2)
    match = torch.tensor([[1, -1, -1, 0], [-1, 3, -1, -1]])
    q, k = matched_features(x1, x2, match, max_matches=100)
    f1, f2 = x1.flatten(2), x2.flatten(2)
    pairs = [(0, 0, 1), (0, 3, 0), (1, 1, 3)]  # (image, view-1 cell, view-2 cell)
    assert torch.equal(q, torch.stack([f1[b, :, i] for b, i, _ in pairs]))
    assert torch.equal(k, torch.stack([f2[b, :, j] for b, _, j in pairs]))
    tau, want = 0.4, 0.0
    for m in range(3):
        logits = [float(F.cosine_similarity(q[m], k[n], 0)) / tau for n in range(3)]
        want += -(logits[m] - math.log(sum(math.exp(v) for v in logits))) / 3
    assert float(point_info_nce(q, k, tau)) == pytest.approx(want, rel=1e-5)
    q2, _ = matched_features(x1, x2, match, max_matches=2)
    assert len(q2) == 2
    empty = matched_features(x1, x2, torch.full((2, 4), -1), 10)
    assert float(point_info_nce(*empty)) == 0.0
