"""`dpr-data make-sample`: a small ScanNet-layout source made from procedural 3D scenes.

Each scene is a textured room with boxes, ray-cast from a camera moving around it. Colour (1296x968,
JPEG) and depth (640x480, zlib uint16 millimetres) are rendered with ScanNet-like but different intrinsics
of one optical centre, so colour and depth agree geometrically only after proper registration. Like real
scans, some frames lost tracking (camera_to_world all -inf), some have mostly invalid depth (sensor
dropout), grazing surfaces and far walls read 0, and IMU records follow the frames. The depth is smooth (exact
planes) unless depth_noise="sensor" adds a structured-light sensor's noise (sensor_noise): real scans' depth,
which PNG compresses far worse.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..engines.local import worker_pool
from .align import scale_intrinsics
from .sens_writer import SensWriter

# ScanNet-like intrinsics (scene0000_00's, rounded): colour at 1296x968, depth at 640x480.
COLOR_SIZE = (1296, 968)
DEPTH_SIZE = (640, 480)
K_COLOR = np.array([[1170.19, 0.0, 647.75], [0.0, 1170.19, 483.75], [0.0, 0.0, 1.0]])
K_DEPTH = np.array([[577.59, 0.0, 318.91], [0.0, 578.73, 242.68], [0.0, 0.0, 1.0]])
DEPTH_MAX_M = 5.0
SAMPLE_SCENES = {"scene0000_00": "train", "scene0001_00": "train", "scene0011_00": "val"}


def frame_is_lost(i: int) -> bool:
    """Frames whose tracking is lost (pose all -inf)."""
    return i % 50 == 20


def frame_has_dropout(i: int) -> bool:
    """Frames where most of the depth is invalid."""
    return i % 50 == 40


@dataclass(frozen=True)
class Scene:
    room: np.ndarray  # (2, 3) min/max corner, metres, z up
    boxes: np.ndarray  # (n, 2, 3)
    colors: np.ndarray  # (6 + n, 3) base colour per surface (6 room walls, then boxes), RGB in [0, 1]

    @classmethod
    def random(cls, rng: np.random.Generator) -> Scene:
        size = rng.uniform([4.0, 3.5, 2.6], [6.0, 5.0, 3.0])
        room = np.stack([np.zeros(3), size])
        boxes = []
        for _ in range(rng.integers(3, 6)):
            dims = rng.uniform([0.4, 0.4, 0.3], [1.2, 1.0, 1.1])
            lo = np.array([rng.uniform(0.3, size[0] - dims[0] - 0.3), rng.uniform(0.3, size[1] - dims[1] - 0.3), 0])
            boxes.append([lo, lo + dims])
        return cls(room, np.array(boxes), rng.uniform(0.15, 0.9, size=(6 + len(boxes), 3)))


def camera_to_world(scene: Scene, t: float) -> np.ndarray:
    """Camera (x right, y down, z forward) to world, on an ellipse around the room looking inwards."""
    lo, hi = scene.room
    c = (lo + hi) / 2
    pos = c + np.array([0.33 * (hi[0] - lo[0]) * np.cos(t), 0.33 * (hi[1] - lo[1]) * np.sin(t), 0.0])
    pos[2] = 1.4 + 0.15 * np.sin(3 * t)
    target = c + np.array([0.6 * np.cos(2.3 * t), 0.6 * np.sin(1.7 * t), -0.35])
    z = target - pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = pos
    return T


def _slabs(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1, t2 = (lo - o) * inv, (hi - o) * inv
    return np.minimum(t1, t2), np.maximum(t1, t2)


def raycast(scene: Scene, pose: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """Per pixel: z-depth (metres, inf for no hit), surface id, hit point (world) and |cos| of incidence."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    d = d_cam @ pose[:3, :3].T.astype(np.float32)  # z-depth is the ray parameter, since d_cam.z == 1
    o = pose[:3, 3].astype(np.float32)
    room, boxes = scene.room.astype(np.float32), scene.boxes.astype(np.float32)
    tmin, tmax = _slabs(o, d, room[0], room[1])
    t = tmax.min(axis=1)  # leaving the room
    axis = tmax.argmin(axis=1)
    sid = axis * 2 + (d[np.arange(len(d)), axis] > 0)
    for b, (lo, hi) in enumerate(boxes):
        bmin, bmax = _slabs(o, d, lo, hi)
        near, far = bmin.max(axis=1), bmax.min(axis=1)
        hit = (near < far) & (near > 0) & (near < t)
        t = np.where(hit, near, t)
        sid = np.where(hit, 6 + b, sid)
        axis = np.where(hit, bmin.argmax(axis=1), axis)
    p = o + d * t[:, None]
    normal = np.zeros_like(d)
    normal[np.arange(len(d)), axis] = 1.0
    cos = np.abs((d * normal).sum(1)) / np.linalg.norm(d, axis=1)
    return t.reshape(h, w), sid.reshape(h, w), p.reshape(h, w, 3), cos.reshape(h, w)


@lru_cache(maxsize=1)
def _grain() -> np.ndarray:
    """Fixed per-pixel sensor grain at the colour size (int16, about +-6 levels)."""
    return np.random.default_rng(1234).integers(-6, 7, size=(COLOR_SIZE[1], COLOR_SIZE[0], 3)).astype(np.int16)


def render_color(scene: Scene, pose: np.ndarray) -> np.ndarray:
    """(968, 1296, 3) uint8 BGR: textured, shaded surfaces plus sensor grain.

    Ray-cast at half resolution (through the correspondingly scaled intrinsics) and upsampled: 4x faster,
    and the geometry still agrees with the depth to a fraction of a depth pixel.
    """
    half = (COLOR_SIZE[0] // 2, COLOR_SIZE[1] // 2)
    _, sid, p, cos = raycast(scene, pose, scale_intrinsics(K_COLOR, 0.5, 0.5), half)
    base = scene.colors[sid]
    q = np.floor(p * 40.0)
    noise = np.modf(np.sin(q @ np.array([12.9898, 78.233, 37.719])) * 43758.5453)[0]
    stripes = 0.5 + 0.5 * np.sin(p[..., 0] * 9.0 + p[..., 1] * 7.0) * np.sin(p[..., 2] * 11.0)
    rgb = base * (0.45 + 0.55 * cos)[..., None] * (0.75 + 0.2 * stripes + 0.1 * np.abs(noise))[..., None]
    img = cv2.resize((rgb[..., ::-1] * 255.0).astype(np.float32), COLOR_SIZE, interpolation=cv2.INTER_LINEAR)
    return np.clip(img + _grain(), 0, 255).astype(np.uint8)


def render_depth(scene: Scene, pose: np.ndarray, rng: np.random.Generator, dropout: bool) -> np.ndarray:
    """(480, 640) uint16 millimetres, 0 where the sensor would read nothing."""
    t, _, _, cos = raycast(scene, pose, K_DEPTH, DEPTH_SIZE)
    mm = np.rint(t * 1000.0)
    invalid = ~np.isfinite(t) | (t > DEPTH_MAX_M) | (cos < 0.12) | (rng.random(t.shape) < 0.01)
    if dropout:
        invalid |= rng.random(t.shape) < 0.75
    return np.where(invalid, 0, mm).astype(np.uint16)


def sensor_noise(mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`mm` (uint16 millimetres, 0 invalid) as a Kinect/Structure-class structured-light sensor would read it:
    axial noise of standard deviation 0.0012 + 0.0019 (z - 0.4)^2 metres (Nguyen, Izadi and Lovell, 3DIMPVT
    2012), quantised in inverse depth by 2.85e-3 per metre (a step of 2.85 mm at 1 m, 25 mm at 3 m), no reading
    where depth jumps by more than 10 cm between neighbours, and 2% of pixels dropped at random."""
    z = mm.astype(np.float64) / 1000.0
    valid = mm > 0
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    z = z + rng.standard_normal(z.shape) * sigma
    q = 2.85e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        z = 1.0 / (np.round((1.0 / z) / q) * q)
    jump = np.zeros_like(valid)
    dz = np.abs(np.diff(mm.astype(np.int32), axis=1)) > 100
    jump[:, 1:] |= dz
    jump[:, :-1] |= dz
    dy = np.abs(np.diff(mm.astype(np.int32), axis=0)) > 100
    jump[1:] |= dy
    jump[:-1] |= dy
    keep = valid & ~jump & (rng.random(z.shape) >= 0.02) & np.isfinite(z) & (z > 0) & (z < 65.535)
    return np.where(keep, np.rint(z * 1000.0), 0).astype(np.uint16)


DEPTH_NOISE = ("none", "sensor")


def write_scene(path: Path, scene: Scene, frames: int, rng: np.random.Generator, unique_frames: int | None = None,
                jpeg_quality: int = 92, progress: bool = False, depth_noise: str = "none") -> None:
    """Write one .sens scan. With unique_frames=K only K frames are rendered and then repeated (poses too):
    fast to make for benchmarks, same decode work per frame."""
    unique = frames if unique_frames is None else min(frames, unique_frames)
    cache: list[tuple[np.ndarray, bytes, bytes]] = []
    with SensWriter(path, intrinsic_color=K_COLOR, intrinsic_depth=K_DEPTH, color_size=COLOR_SIZE,
                    depth_size=DEPTH_SIZE) as w:
        for i in tqdm(range(frames), desc=path.stem, unit="frame", disable=not progress, leave=False):
            if i < unique:
                pose = camera_to_world(scene, 2 * np.pi * i / max(unique, 8))
                color = cv2.imencode(".jpg", render_color(scene, pose), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])[1]
                depth = render_depth(scene, pose, rng, frame_has_dropout(i))
                if depth_noise == "sensor":
                    depth = sensor_noise(depth, rng)
                cache.append((pose, color.tobytes(), zlib.compress(depth.tobytes(), 1)))
            pose, color, depth = cache[i % unique]
            if frame_is_lost(i):
                pose = np.full((4, 4), -np.inf)
            w.add(pose, color, depth, ts_color=i * 33_333, ts_depth=i * 33_333 + 1_000)
        w.close(imu_records=3)


def _write_sample_scene(args: tuple[Path, str, int, int, tuple[int, int | None], str]) -> str:
    path, scene_id, n, seed, (frames, unique), depth_noise = args
    rng = np.random.default_rng([seed, n])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_scene(path, Scene.random(rng), frames, rng, unique, depth_noise=depth_noise)
    return scene_id


def make_sample(directory: str | os.PathLike, frames: int = 60, seed: int = 0,
                scenes: dict[str, str] | None = None, unique_frames: int | None = None,
                progress: bool = True, workers: int = 0, depth_noise: str = "none") -> list[str]:
    """Write DIR/scans/<scene>/<scene>.sens for each sample scene, one process per scene up to `workers`
    (0: all cores); returns the scene ids. Scene n is seeded by (seed, n), so the files do not depend on
    the number of processes. depth_noise="sensor": sensor_noise on every depth frame (DEPTH_NOISE)."""
    if depth_noise not in DEPTH_NOISE:
        raise ValueError(f"depth_noise must be one of {', '.join(DEPTH_NOISE)}, got {depth_noise!r}")
    out = Path(directory)
    ids = list(scenes or SAMPLE_SCENES)
    jobs = [(out / "scans" / sid / f"{sid}.sens", sid, n, seed, (frames, unique_frames), depth_noise)
            for n, sid in enumerate(ids)]
    workers = min(workers or len(os.sched_getaffinity(0)), len(jobs))
    bar = tqdm(total=len(jobs), desc="make-sample", unit="scene", disable=not progress)
    if workers <= 1:
        for job in jobs:
            _write_sample_scene(job)
            bar.update()
    else:
        with worker_pool(workers) as pool:
            for _ in pool.map(_write_sample_scene, jobs):
                bar.update()
    bar.close()
    return ids
