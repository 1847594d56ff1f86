"""One chunk of a scan's selected frames -> sample records in a staging tar (runs in worker processes).

A sample is `<scene_id>/<frame_index:06d>` with members
  jpg        RGB in the depth camera's grid, at the stored size
  depth.png  uint16 PNG, millimetres, 0 = invalid (or depth.npy.zst with --depth-codec zstd: the same values,
             a zstd-compressed .npy; shards/depth_codec.py)
  json       scene_id, frame_index, timestamp_color, timestamp_depth, camera_to_world (4x4, camera to world,
             metres), intrinsics (3x3 at the stored size), depth_unit (0.001: metres per stored unit), width, height
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from ..errors import SourceError
from ..shards.depth_codec import encode_depth
from ..shards.manifest import write_json_atomic
from ..shards.writer import TarFileWriter
from .align import AlignPlan, depth_to_millimetres
from .sens import DamagedFrame, FrameEntry, decode_color, decode_depth
from .source import SceneSource, open_scan

DEPTH_UNIT = 0.001  # metres per stored depth unit

INDEX_SCHEMA = pa.schema([
    ("key", pa.string()),
    ("split", pa.string()),
    ("shard", pa.string()),
    ("scene", pa.string()),
    ("frame", pa.int32()),
    ("timestamp_color", pa.int64()),
    ("timestamp_depth", pa.int64()),
    ("camera_to_world", pa.list_(pa.float32(), 16)),
    ("depth_valid_fraction", pa.float32()),
    ("depth_min_m", pa.float32()),
    ("depth_max_m", pa.float32()),
    ("depth_mean_m", pa.float32()),
])


@dataclass(frozen=True)
class EncodeOptions:
    out_size: tuple[int, int]
    jpeg_quality: int
    max_invalid_depth: float
    depth_codec: str = "png"


@dataclass(frozen=True)
class ChunkTask:
    scene: SceneSource
    split: str
    chunk: int
    entries: tuple[FrameEntry, ...]
    staging_tar: Path
    options: EncodeOptions

    @property
    def staging_json(self) -> Path:
        return self.staging_tar.with_suffix(".json")


@dataclass
class ChunkResult:
    scene_id: str
    chunk: int
    num_frames: int
    status: str = "ok"
    error: str | None = None
    frames_written: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    rows: list[dict] = field(default_factory=list)
    tar_bytes: int = 0
    tar_sha256: str = ""


def sample_key(scene_id: str, frame_index: int) -> str:
    return f"{scene_id}/{frame_index:06d}"


@lru_cache(maxsize=2)
def _open(scene: SceneSource, options: EncodeOptions):
    """A per-process cache: a worker handles consecutive chunks of a scan with one open file and one plan."""
    reader = open_scan(scene)
    h = reader.header
    plan = AlignPlan.create(
        intrinsic_color=h.intrinsic_color, color_size=(h.color_width, h.color_height),
        intrinsic_depth=h.intrinsic_depth, depth_size=(h.depth_width, h.depth_height),
        out_size=options.out_size, extrinsic_color=h.extrinsic_color, extrinsic_depth=h.extrinsic_depth,
        color_compression=h.color_compression,
    )
    return reader, plan


def encode_frame(scene_id: str, entry: FrameEntry, rgb_bgr: np.ndarray, depth_mm: np.ndarray,
                 intrinsics: np.ndarray, jpeg_quality: int, depth_codec: str = "png") -> dict[str, bytes]:
    """The members of one sample, in order: jpg, the depth member of `depth_codec`, json."""
    ok1, jpg = cv2.imencode(".jpg", rgb_bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    assert ok1
    depth_ext, depth = encode_depth(depth_mm, depth_codec)
    meta = {
        "scene_id": scene_id,
        "frame_index": entry.index,
        "timestamp_color": entry.timestamp_color,
        "timestamp_depth": entry.timestamp_depth,
        "camera_to_world": entry.camera_to_world.astype(float).tolist(),
        "intrinsics": np.asarray(intrinsics, dtype=float).tolist(),
        "depth_unit": DEPTH_UNIT,
        "width": int(depth_mm.shape[1]),
        "height": int(depth_mm.shape[0]),
    }
    return {"jpg": jpg.tobytes(), depth_ext: depth,
            "json": json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()}


def _depth_stats(depth_mm: np.ndarray) -> dict[str, float]:
    valid = depth_mm[depth_mm > 0]
    if valid.size == 0:
        return {"depth_valid_fraction": 0.0, "depth_min_m": float("nan"), "depth_max_m": float("nan"),
                "depth_mean_m": float("nan")}
    return {
        "depth_valid_fraction": valid.size / depth_mm.size,
        "depth_min_m": float(valid.min()) * DEPTH_UNIT,
        "depth_max_m": float(valid.max()) * DEPTH_UNIT,
        "depth_mean_m": float(valid.mean()) * DEPTH_UNIT,
    }


def process_chunk(task: ChunkTask) -> ChunkResult:
    """Decode, check, align and encode a chunk's frames into its staging tar; never raises a SourceError."""
    cv2.setNumThreads(1)  # parallelism is across processes
    scene = task.scene
    result = ChunkResult(scene.scene_id, task.chunk, len(task.entries))
    dropped: Counter[str] = Counter()
    writer = None
    try:
        reader, plan = _open(scene, task.options)
        h = reader.header
        writer = TarFileWriter(task.staging_tar)
        for entry in task.entries:
            where = f"{scene.path} frame {entry.index}"
            raw = reader.read(entry)
            depth = decode_depth(raw.depth_bytes, h.depth_compression, h.depth_width, h.depth_height, where)
            invalid = 1.0 - np.count_nonzero(depth) / depth.size
            if invalid > task.options.max_invalid_depth:
                dropped["invalid_depth"] += 1
                continue
            try:
                color = decode_color(raw.color_bytes, h.color_compression, h.color_width, h.color_height,
                                     plan.color_reduce, where)
            except DamagedFrame:
                dropped["damaged_color"] += 1
                continue
            depth_mm = plan.depth(depth_to_millimetres(depth, h.depth_shift))
            members = encode_frame(scene.scene_id, entry, plan.color(color), depth_mm, plan.intrinsics,
                                   task.options.jpeg_quality, task.options.depth_codec)
            key = sample_key(scene.scene_id, entry.index)
            writer.add(key, members)
            result.rows.append({
                "key": key, "split": task.split, "scene": scene.scene_id, "frame": entry.index,
                "timestamp_color": entry.timestamp_color, "timestamp_depth": entry.timestamp_depth,
                "camera_to_world": entry.camera_to_world.reshape(-1).tolist(), **_depth_stats(depth_mm),
            })
        info = writer.close()
        writer = None
    except SourceError as e:
        if writer is not None:
            writer.abort()
        _open.cache_clear()
        result.status, result.error, result.rows = "error", str(e), []
        return result
    result.frames_written = len(result.rows)
    result.dropped = dict(dropped)
    result.tar_bytes, result.tar_sha256 = info.num_bytes, info.sha256
    write_json_atomic(task.staging_json, result.__dict__)
    return result


def load_staged(task: ChunkTask) -> ChunkResult | None:
    """The result of a chunk staged by an earlier run, if its tar is still there and of the recorded size."""
    try:
        d = json.loads(task.staging_json.read_text())
        r = ChunkResult(**d)
    except (OSError, ValueError, TypeError):
        return None
    if r.status != "ok" or r.num_frames != len(task.entries):
        return None
    try:
        data = task.staging_tar.read_bytes()
    except OSError:
        return None
    if len(data) != r.tar_bytes or hashlib.sha256(data).hexdigest() != r.tar_sha256:
        return None
    return r
