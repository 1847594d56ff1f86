"""A contact sheet of a build's first samples: each image member side by side, depth as a colour map."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError, ShardError
from ..shards.decode import decode_member
from ..shards.depth_codec import DEPTH_MEMBERS
from .manifest import STATE_ONLY, read_manifest, state_only
from .writer import iter_tar_samples

DEPTH_RANGE_MM = (300, 5000)


def _tile(ext: str, img: np.ndarray) -> np.ndarray:
    if ext.endswith(DEPTH_MEMBERS):  # a frame's depth.png or depth.npy.zst, a camera's <cam>.depth.*
        lo, hi = DEPTH_RANGE_MM
        scaled = np.clip((img.astype(np.float32) - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8)
        tile = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
        tile[img == 0] = 0  # invalid depth is black
        return tile
    return img[..., ::-1] if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")


def check_preview_path(path: str | os.PathLike) -> Path:
    """One ConfigError line unless `path` can take an image: a known image suffix, not a folder, and no file where a
    parent folder must go."""
    path = Path(path)
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise ConfigError(f"--preview {path}: name an image file ({', '.join(IMAGE_SUFFIXES)})")
    if path.is_dir():
        raise ConfigError(f"--preview {path}: is a folder; name an image file in it")
    blocked = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        raise ConfigError(f"--preview {path}: {blocked} is a file, not a folder")
    return path


def write_preview(out: str | os.PathLike, path: str | os.PathLike, samples: int = 8) -> Path:
    """Write an image of up to `samples` samples (spread over the splits), one row each, key written on it."""
    out, path = Path(out), check_preview_path(path)
    m = read_manifest(out)
    if state_only(m):  # no shard to scan
        raise ShardError(f"{out}: {STATE_ONLY}: no images to preview")
    shards = [out / s.path for rec in m.splits.values() for s in rec.shards[:1]]
    per_shard = max(1, -(-samples // max(1, len(shards))))
    rows = []
    for shard in shards:
        for n, (key, members) in enumerate(iter_tar_samples(shard)):
            if n >= per_shard or len(rows) >= samples:
                break
            tiles = [_tile(ext, decode_member(ext, data)) for ext, data in members.items()
                     if ext in ("jpg", "png") or ext.endswith(".png") or ext.endswith(DEPTH_MEMBERS)]
            if not tiles:
                continue
            h = tiles[0].shape[0]
            row = np.concatenate([cv2.resize(t, (t.shape[1] * h // t.shape[0], h)) for t in tiles], axis=1)
            cv2.putText(row, key, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            rows.append(row)
    if not rows:
        raise ShardError(f"{out}: no image samples to preview")
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(path.suffix.lower(), sheet)
    if not ok:
        raise ConfigError(f"--preview {path}: OpenCV cannot write {path.suffix} images")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)
    return path
