"""dpr_data.geometry against a ray-cast scene of known geometry: a room with a box in it, seen from two poses."""

import numpy as np
import pytest

from dpr_data.geometry import correspondences, frustum_overlap, overlap, project

ROOM = (np.array([-2.0, -2.0, -1.5]), np.array([2.0, 2.0, 1.5]))  # seen from inside
BOX = (np.array([-0.4, -0.4, -0.4]), np.array([0.4, 0.4, 0.4]))    # an occluder, seen from outside
W, H = 80, 60
K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])


def look_at(eye, target, up=(0, 0, 1.0)):
    """camera_to_world with OpenCV axes (x right, y down, z forward)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def cast(T, pixels):
    """(M, 2) float pixels -> (z-depth (M,), world points (M, 3)) of the first surface each ray meets."""
    d_cam = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pixels))], 1)
    o, d = T[:3, 3], d_cam @ T[:3, :3].T  # t along d is the z-depth (d_cam has z = 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = (ROOM[0] - o) / d, (ROOM[1] - o) / d
        t_room = np.where(d > 0, hi, lo)
        t_room = np.where(np.isfinite(t_room) & (t_room > 0), t_room, np.inf).min(1)
        a, b = (BOX[0] - o) / d, (BOX[1] - o) / d
        t_in, t_out = np.minimum(a, b).max(1), np.maximum(a, b).min(1)
    t = np.where((t_in <= t_out) & (t_in > 0), np.minimum(t_in, t_room), t_room)
    return t, o + t[:, None] * d


def render(T):
    ys, xs = np.mgrid[0:H, 0:W]
    t, _ = cast(T, np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    return t.reshape(H, W)


T1 = look_at(np.array([1.6, -1.2, 0.3]), [0.0, 0.0, 0.0])
T2 = look_at(np.array([1.5, 1.3, 0.6]), [0.0, 0.2, 0.0])


def test_identical_frames_match_every_valid_pixel_to_itself():
    d = render(T1)
    d[5:9, 10:20] = 0  # invalid depth is never matched
    p1, p2 = correspondences(d, K, T1, d, K, T1)
    assert len(p1) == (d > 0).sum()
    np.testing.assert_allclose(p2, p1, atol=1e-9)
    # stride 3: the matches of the pixels whose x and y are multiples of 3, the same as those of a frame that
    # has depth there only
    q1, q2 = correspondences(d, K, T1, render(T2), K, T2, stride=3)
    only = np.zeros_like(d)
    only[::3, ::3] = d[::3, ::3]
    r1, r2 = correspondences(only, K, T1, render(T2), K, T2)
    assert len(q1) > 100 and (q1 % 3 == 0).all()
    np.testing.assert_array_equal(q1, r1)
    np.testing.assert_array_equal(q2, r2)


def reprojection_errors(p1, p2):
    """Camera 2's own ray through each matched sub-pixel position meets a surface; its distance (px) from the
    frame 1 pixel when projected back: under 0.5 px when the match is the same surface point."""
    _, Q = cast(T2, p2)
    back, _ = project(Q, K, T1)
    return np.linalg.norm(back - p1, axis=1)


@pytest.mark.parametrize("quantised", [False, True])
def test_every_match_is_the_same_surface_point_and_hidden_or_outside_pixels_are_left_out(quantised):
    d1, d2 = render(T1), render(T2)
    if quantised:  # as stored: millimetres
        d1, d2 = np.round(d1 * 1000) / 1000, np.round(d2 * 1000) / 1000
    # what should match: frame 1 pixels whose point camera 2 sees (in its frame, not hidden by the box)
    ys, xs = np.mgrid[0:H, 0:W]
    pix = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    _, P_all = cast(T1, pix)
    proj, z = project(P_all, K, T2)
    inside = (z > 0) & (proj[:, 0] >= -0.5) & (proj[:, 0] < W - 0.5) & (proj[:, 1] >= -0.5) & (proj[:, 1] < H - 0.5)
    _, seen = cast(T2, np.where(inside[:, None], proj, 0.0))
    visible = inside & (np.linalg.norm(seen - P_all, axis=1) < 1e-3 * np.linalg.norm(P_all - T2[:3, 3], axis=1))
    hidden = inside & ~visible
    assert (~inside).sum() > 100 and hidden.sum() > 50  # the scene really has both kinds

    def matched(p1, which):
        return len(set(map(tuple, p1.astype(int))) & set(map(tuple, pix[which].astype(int))))

    # a tight depth agreement: every match is the same surface point (independent check: ray-cast from camera 2),
    # no hidden pixel is matched, and most visible ones are
    p1, p2 = correspondences(d1, K, T1, d2, K, T2, max_depth_error=0.005)
    err = reprojection_errors(p1, p2)
    assert err.max() < 0.5, np.sort(err)[-5:]
    assert matched(p1, hidden) == 0 and matched(p1, ~inside) == 0 and len(p1) >= 0.9 * visible.sum()
    # the default 5% also accepts a hidden face within 5% of the depth of the face in front of it (beside the
    # box's edges, where two faces meet): a few
    p1, p2 = correspondences(d1, K, T1, d2, K, T2)
    assert (reprojection_errors(p1, p2) >= 0.5).mean() < 0.03
    assert matched(p1, ~inside) == 0 and matched(p1, hidden) < 0.05 * hidden.sum()
    assert len(p1) >= 0.95 * visible.sum()
    assert overlap(d1, K, T1, d2, K, T2) == pytest.approx(len(p1) / d1.size)


def test_frustum_overlap_estimates_from_poses_alone():
    d1 = render(T1)
    est = frustum_overlap(K, T1, (W, H), float(d1.mean()), K, T2, (W, H))
    assert frustum_overlap(K, T1, (W, H), 2.0, K, T1, (W, H)) == 1.0
    away = look_at(np.array([1.6, -1.2, 0.3]), [3.0, -3.0, 0.3])  # facing the other way
    assert frustum_overlap(K, T1, (W, H), 2.0, K, away, (W, H)) == 0.0
    assert abs(est - overlap(d1, K, T1, render(T2), K, T2)) < 0.35  # a coarse estimate, for picking candidates
