"""Camera maths on stored frames: back-projection, projection, and pixel correspondences between two frames.

Conventions (those of build-scannet's shards): depth in metres, 0 = invalid; `K` the 3x3 intrinsics at the stored
size, pixel (x, y) centred on integer coordinates (OpenCV's convention; align.scale_intrinsics keeps it); `T` the
4x4 camera_to_world pose with OpenCV camera axes (x right, y down, z forward), metres.
"""

from __future__ import annotations

import numpy as np


def backproject(depth: np.ndarray, K: np.ndarray, T: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) depth -> (pixels (M, 2) float x, y of the valid pixels, points (M, 3) world coordinates); with
    `stride` s, only the pixels whose x and y are multiples of s."""
    ys, xs = np.nonzero(depth[::stride, ::stride] > 0)
    ys, xs = ys * stride, xs * stride
    z = depth[ys, xs].astype(np.float64)
    K = np.asarray(K, np.float64)
    cam = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], 1)
    T = np.asarray(T, np.float64)
    return np.stack([xs, ys], 1).astype(np.float64), cam @ T[:3, :3].T + T[:3, 3]


def project(points: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) world points -> (pixels (M, 2) float x, y in the camera of pose T, depth z (M,) along its axis)."""
    T = np.asarray(T, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    cam = (points - t) @ R  # world -> camera: R^T (p - t)
    z = cam[:, 2]
    K = np.asarray(K, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        px = np.stack([K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]], 1)
    return px, z


def correspondences(depth1: np.ndarray, K1: np.ndarray, T1: np.ndarray, depth2: np.ndarray, K2: np.ndarray,
                    T2: np.ndarray, max_depth_error: float = 0.05, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pixel matches between two frames of one scene: (pixels1 (M, 2), pixels2 (M, 2)) float (x, y); with
    `stride` s, from frame 1's pixels whose x and y are multiples of s only.

    Every valid-depth pixel of frame 1 is back-projected and projected into frame 2; it is kept when it lands in
    front of camera 2, inside frame 2 (on a pixel's area: -0.5 <= x < W - 0.5), the (up to) four pixels of frame 2 around
    where it lands all have valid depth, and their bilinear depth there agrees with the projected depth within
    `max_depth_error` (relative): so pixels hidden from camera 2 (something nearer there), most points landing
    on a depth edge (the interpolation mixes both sides) and surfaces that moved are left out. pixels2 is where the point projects (sub-pixel), not the nearest pixel."""
    if depth1.ndim != 2 or depth2.ndim != 2:
        raise ValueError(f"depths must be (H, W), got {depth1.shape} and {depth2.shape}")
    px1, world = backproject(depth1, K1, T1, stride)
    px2, z = project(world, K2, T2)
    h, w = depth2.shape
    with np.errstate(invalid="ignore"):
        inside = (z > 1e-6) & (px2[:, 0] >= -0.5) & (px2[:, 0] < w - 0.5) & (px2[:, 1] >= -0.5) & (px2[:, 1] < h - 0.5)
    px1, px2, z = px1[inside], px2[inside], z[inside]
    # frame 2's depth where the point lands: bilinear over the (up to) four pixels around it, all of them valid
    snapped = np.round(px2)  # within 1e-6 px of a pixel centre (rounding error): that pixel alone
    near = np.abs(px2 - snapped) < 1e-6
    at = np.where(near, snapped, px2)
    x0, y0 = np.floor(at[:, 0]), np.floor(at[:, 1])
    fx, fy = at[:, 0] - x0, at[:, 1] - y0
    d2 = np.zeros(len(z))
    valid = np.ones(len(z), bool)
    for gx, wx in ((x0, 1 - fx), (x0 + 1, fx)):
        for gy, wy in ((y0, 1 - fy), (y0 + 1, fy)):
            wgt = wx * wy
            nx = np.clip(gx.astype(np.int64), 0, w - 1)
            ny = np.clip(gy.astype(np.int64), 0, h - 1)
            d = depth2[ny, nx].astype(np.float64)
            valid &= (d > 0) | (wgt == 0)  # a neighbour with no weight (the point is on a pixel row/column) is moot
            d2 += wgt * d
    agree = valid & (np.abs(d2 - z) <= max_depth_error * z)
    return px1[agree], px2[agree]


def overlap(depth1: np.ndarray, K1: np.ndarray, T1: np.ndarray, depth2: np.ndarray, K2: np.ndarray, T2: np.ndarray,
            max_depth_error: float = 0.05) -> float:
    """The share of frame 1's pixels (all of them, valid depth or not) with a correspondence in frame 2."""
    return len(correspondences(depth1, K1, T1, depth2, K2, T2, max_depth_error)[0]) / depth1.size


def frustum_overlap(K1: np.ndarray, T1: np.ndarray, size1: tuple[int, int], depth1: float, K2: np.ndarray,
                    T2: np.ndarray, size2: tuple[int, int], grid: int = 16) -> float:
    """An estimate of `overlap` from poses alone (no depth decoded): a grid x grid lattice of frame 1's pixels,
    each at `depth1` metres (e.g. the frame's mean depth from index.parquet), projected into frame 2; the share
    that lands inside it in front of the camera. What pair planning uses to pick candidate pairs."""
    w1, h1 = size1
    xs, ys = np.meshgrid((np.arange(grid) + 0.5) * w1 / grid - 0.5, (np.arange(grid) + 0.5) * h1 / grid - 0.5)
    d = np.full(xs.size, float(depth1))
    K1 = np.asarray(K1, np.float64)
    cam = np.stack([(xs.ravel() - K1[0, 2]) / K1[0, 0] * d, (ys.ravel() - K1[1, 2]) / K1[1, 1] * d, d], 1)
    T1 = np.asarray(T1, np.float64)
    px, z = project(cam @ T1[:3, :3].T + T1[:3, 3], K2, T2)
    w2, h2 = size2
    with np.errstate(invalid="ignore"):
        ok = (z > 1e-6) & (px[:, 0] >= -0.5) & (px[:, 0] < w2 - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] < h2 - 0.5)
    return float(ok.mean())
