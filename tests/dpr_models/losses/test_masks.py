"""Positive masks on hand-built boxes and depths."""

import torch

from dpr_models.losses.masks import cell_centres, depth_mask, image_mask, normalise_depth

F_ = 4
N = F_ * F_


def box(x0, y0, x1, y1):
    return torch.tensor([[x0, y0, x1, y1]], dtype=torch.float32)


def test_identical_crops_each_cell_positive_with_itself():
    c = box(0.1, 0.2, 0.6, 0.7)
    m = image_mask(c, c, F_, 0.3)[0]
    assert m.diagonal().all()
    assert m.sum() == N  # a square cell's neighbours are 1/sqrt(2) = 0.707 diagonals away
    assert image_mask(c, c, F_, 0.7)[0].sum() == N
    wide = box(0.0, 0.0, 0.5, 0.25)  # cells 0.125 x 0.0625: vertical neighbours 0.45 diagonals apart
    assert image_mask(wide, wide, F_, 0.5)[0].sum() == N + 2 * (F_ - 1) * F_


def test_disjoint_crops_have_no_positives():
    assert not image_mask(box(0, 0, 0.4, 0.4), box(0.6, 0.6, 1.0, 1.0), F_, 0.7).any()


def test_a_flipped_view_places_its_cells_on_the_mirrored_crop():
    """The same crop, flipped: cell j of the flipped view sees view position u_j of the mirrored crop, i.e. crop
    position 1 - u_j. The encoder's cells are centred on view pixel 32 j, not symmetric about the middle, so cell
    j is not cell F-1-j's mirror (31 px off at 224 px, 15 at 112): the centres say where each really looks."""
    from dpr_data.loaders.cells import cell_centres as view_centres

    c, flipped = box(0.2, 0.2, 0.6, 0.6), box(0.6, 0.2, 0.2, 0.6)  # same box, x0 and x1 swapped
    for resolution in (112, 128, 224):
        f = -(-resolution // 32)
        u = torch.tensor(view_centres(resolution), dtype=torch.float32)
        got = cell_centres(flipped, f, resolution)[0].reshape(f, f, 2)
        assert torch.allclose(got[0, :, 0], 0.2 + (1 - u) * 0.4) and torch.allclose(got[:, 0, 1], 0.2 + u * 0.4)
        plain = cell_centres(c, f, resolution)[0].reshape(f, f, 2)
        assert torch.allclose(plain[0, :, 0], 0.2 + u * 0.4)
    m = image_mask(c, flipped, 7, 0.3, 224)[0]  # 31 px is 0.68 of a cell's diagonal: not within T = 0.3
    assert not any(m[i * 7 + j, i * 7 + (6 - j)] for i in range(7) for j in range(7))


def test_cells_have_the_encoders_stride_at_any_resolution():
    """At 112 px a cell is 32/112 of the view (PixPro's code would take 1/4): the diagonal, and so T, scale with it."""
    from dpr_models.losses.masks import cell_diagonal

    c = box(0.0, 0.0, 1.0, 1.0)
    assert torch.allclose(cell_diagonal(c, 4, 112), torch.tensor([2 ** 0.5 * 32 / 112]))
    assert torch.allclose(cell_diagonal(c, 7, 224), torch.tensor([2 ** 0.5 / 7]))
    import pytest

    with pytest.raises(ValueError, match="4x4 feature map"):
        cell_centres(c, 4, 224)


def test_a_depth_step_splits_positives_and_invalid_cells_never_count():
    depth = torch.ones(1, 1, F_, F_)
    depth[..., F_ // 2:] = 3.0  # a step between the left and right halves
    valid = torch.ones(1, 1, F_, F_, dtype=torch.bool)
    valid[0, 0, 0, 0] = False
    d1, d2 = normalise_depth(depth, depth, valid, valid, "max", 10.0)
    m = depth_mask(d1, d2, valid, valid, 0.1)[0]
    left = [i * F_ + j for i in range(F_) for j in range(F_ // 2)]
    right = [i * F_ + j for i in range(F_) for j in range(F_ // 2, F_)]
    assert not m[left][:, right].any() and not m[right][:, left].any()
    assert m[left[1:]][:, left[1:]].all()
    assert not m[0].any() and not m[:, 0].any()  # the invalid cell
    c = box(0.0, 0.0, 1.0, 1.0)
    both = image_mask(c, c, F_, 0.7)[0] & m
    assert both.sum() < image_mask(c, c, F_, 0.7)[0].sum()


def test_minmax_normalisation_shares_one_scale_across_views():
    d1 = torch.tensor([[[[1.0, 2.0], [3.0, 0.0]]]])
    d2 = torch.tensor([[[[5.0, 2.0], [1.0, 1.0]]]])
    v1, v2 = d1 > 0, d2 > 0
    n1, n2 = normalise_depth(d1, d2, v1, v2, "minmax")
    assert torch.allclose(n1[0, :3], torch.tensor([0.0, 0.25, 0.5])) and n2[0, 0] == 1.0


def test_minmax_over_the_frame_range_and_a_minimum_span():
    """With the frame's range (what the loader carries) the crops' own cells do not set the scale: two crops of a
    near wall in a deep room keep the room's scale; a flat frame is spread over min_span, not stretched."""
    d1 = torch.tensor([[[[2.0, 2.1], [2.2, 2.3]]]])
    v = d1 > 0
    n1, _ = normalise_depth(d1, d1, v, v, "minmax", depth_range=torch.tensor([[1.0, 5.0]]))
    assert torch.allclose(n1[0], (d1.flatten() - 1.0) / 4.0)
    n1, _ = normalise_depth(d1, d1, v, v, "minmax", min_span=1.0, depth_range=torch.tensor([[2.0, 2.3]]))
    assert torch.allclose(n1[0], d1.flatten() - 2.0)  # 0.3 m of range taken as 1 m
    crops_only, _ = normalise_depth(d1, d1, v, v, "minmax", min_span=0.0)
    assert torch.allclose(crops_only[0], torch.tensor([0.0, 1 / 3, 2 / 3, 1.0]), atol=1e-5)
