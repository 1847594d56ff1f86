"""`dpr-data verify OUT`: every shard re-hashed against the manifest, every sample decoded, counts checked."""

from __future__ import annotations

import hashlib
import os
import tarfile
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from ..errors import ShardError
from ..shards.decode import DecodeError, decode_member
from ..shards.depth_codec import DEPTH_MEMBERS
from ..storage import as_path
from .index import read_index
from .manifest import read_manifest
from .writer import iter_tar_samples


def sha256_file(path: str | os.PathLike, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with as_path(path).open("rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class VerifyReport:
    problems: list[str] = field(default_factory=list)
    shards: int = 0
    samples: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def _check_sample(key: str, members: dict[str, bytes], decoded: dict | None = None) -> list[str]:
    problems = []
    decoded = {} if decoded is None else decoded
    for ext, data in members.items():
        try:
            decoded[ext] = decode_member(ext, data)
        except DecodeError as e:
            problems.append(f"{key}.{ext}: {e}")
    meta = decoded.get("json")
    if isinstance(meta, dict) and "width" in meta and "height" in meta:
        for ext, v in decoded.items():
            if ext != "json" and hasattr(v, "shape") and v.shape[:2] != (meta["height"], meta["width"]):
                problems.append(f"{key}.{ext}: {v.shape[1]}x{v.shape[0]}, its json says "
                                f"{meta['width']}x{meta['height']}")
    return problems


def verify(out: str | os.PathLike, progress: bool = False) -> VerifyReport:
    """Check OUT (a folder or a URL) against its manifest and index; each problem is one line naming the shard (and
    key)."""
    out = as_path(out, ShardError)
    manifest = read_manifest(out)
    report = VerifyReport()
    if not manifest.complete:
        report.problems.append(f"{out}: the build is not complete (rerun it to finish)")
    index_keys = None
    index_order: dict[str, list[str]] = {}  # ScanNet: shard -> its keys in index order (a frame's position in it)
    frame_rows: dict[tuple[str, str], dict] = {}  # ScanNet: (shard, key) -> its index row
    traj_rows: dict[int, dict] = {}  # demos: trajectory -> its index row
    seen_trajs: dict[int, dict] = {}  # demos: what the shards' json say of each trajectory
    try:
        index = read_index(out)
        if "key" in index.column_names:  # one row per sample (ScanNet)
            index_keys = Counter(zip(index["shard"].to_pylist(), index["key"].to_pylist()))
            counts = Counter(index["split"].to_pylist())
            frame_rows = {(r["shard"], r["key"]): r for r in index.to_pylist()}
            for shard_path, key in zip(index["shard"].to_pylist(), index["key"].to_pylist()):
                index_order.setdefault(shard_path, []).append(key)
        else:  # one row per trajectory (demos): its length in steps
            counts = Counter()
            for split, n in zip(index["split"].to_pylist(), index["length"].to_pylist()):
                counts[split] += n
            traj_rows = {int(r["trajectory"]): r for r in index.to_pylist() if "trajectory" in r}
        for split, rec in manifest.splits.items():
            if counts.get(split, 0) != rec.num_samples:
                report.problems.append(f"{out}/index.parquet: {counts.get(split, 0)} samples for split {split}, "
                                       f"manifest says {rec.num_samples}")
    except ShardError as e:
        report.problems.append(str(e))
    shards = [(split, s) for split, rec in manifest.splits.items() for s in rec.shards]
    for split, shard in tqdm(shards, desc="verify", unit="shard", disable=not progress):
        path = out / shard.path
        report.shards += 1
        if not path.is_file():
            report.problems.append(f"{path}: missing")
            continue
        if sha256_file(path) != shard.sha256:
            report.problems.append(f"{path}: sha256 differs from the manifest's")
        n, keys = 0, []
        try:
            for key, members in iter_tar_samples(path):
                n += 1
                keys.append(key)
                decoded: dict = {}
                report.problems.extend(f"{path}: {p}" for p in _check_sample(key, members, decoded))
                if index_keys is not None and index_keys[(shard.path, key)] != 1:
                    report.problems.append(f"{path}: {key}: not in index.parquet for this shard")
                elif (shard.path, key) in frame_rows:
                    report.problems.extend(f"{path}: {key}: {p}"
                                           for p in _frame_row_problems(frame_rows[(shard.path, key)], split, decoded))
                elif traj_rows and isinstance(decoded.get("json"), dict):
                    _note_step(seen_trajs, decoded["json"], split, shard.path)
        except (tarfile.TarError, ValueError, OSError) as e:
            report.problems.append(f"{path}: not a readable tar after {n} samples: {e}")
        report.samples += n
        listed = index_order.get(shard.path, [])
        if index_keys is not None and sorted(listed) == sorted(keys) and listed != keys:
            first = next(i for i, (a, b) in enumerate(zip(listed, keys)) if a != b)
            report.problems.append(f"{out}/index.parquet: lists {path}'s samples in another order than the shard "
                                   f"holds them (row {first} of the shard's rows is {listed[first]}, sample {first} "
                                   f"is {keys[first]}; frame pairs read each frame at its position)")
        if n != shard.num_samples:
            report.problems.append(f"{path}: {n} samples, manifest says {shard.num_samples}")
        if sum(s.num_samples for s in manifest.splits[split].shards) != manifest.splits[split].num_samples:
            report.problems.append(f"{out}/manifest.json: split {split} counts do not add up")
    report.problems.extend(f"{out}/index.parquet: {p}" for p in _trajectory_row_problems(traj_rows, seen_trajs))
    return report


def _differ(a, b) -> bool:
    """Whether two index values differ, floats compared as the index stores them (float32; NaN equal to NaN)."""
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            return (a is None) != (b is None)
        return not np.allclose(np.float32(a), np.float32(b), rtol=1e-6, atol=0, equal_nan=True)
    return a != b


def _frame_row_problems(row: dict, split: str, decoded: dict) -> list[str]:
    """A ScanNet index row against its sample: split, scene, frame, timestamps and pose from the json, the depth
    statistics recomputed from the depth member."""
    meta = decoded.get("json")
    if not isinstance(meta, dict):
        return []
    want = {"split": split, "scene": meta.get("scene_id"), "frame": meta.get("frame_index"),
            "timestamp_color": meta.get("timestamp_color"), "timestamp_depth": meta.get("timestamp_depth")}
    depth = next((decoded[ext] for ext in DEPTH_MEMBERS if ext in decoded), None)
    if isinstance(depth, np.ndarray):
        unit = float(meta.get("depth_unit", 0.001))
        valid = depth[depth > 0]
        want["depth_valid_fraction"] = valid.size / depth.size if depth.size else 0.0
        for name, f in (("depth_min_m", np.min), ("depth_max_m", np.max), ("depth_mean_m", np.mean)):
            want[name] = float(f(valid)) * unit if valid.size else float("nan")
    problems = [f"index.parquet's {k} is {row.get(k)!r}, the sample says {v!r}" for k, v in want.items()
                if k in row and _differ(row[k], v)]
    pose = meta.get("camera_to_world")
    if pose is not None and row.get("camera_to_world") is not None and not np.array_equal(
            np.asarray(pose, np.float32).reshape(-1), np.asarray(row["camera_to_world"], np.float32)):
        problems.append("index.parquet's camera_to_world differs from the sample's json")
    return problems


def _note_step(seen: dict[int, dict], meta: dict, split: str, shard: str) -> None:
    t = meta.get("trajectory")
    if not isinstance(t, int):
        return
    d = seen.setdefault(t, {"steps": 0, "seeds": set(), "splits": set(), "shards": set(), "last": (-1, None)})
    d["steps"] += 1
    d["seeds"].add(meta.get("seed"))
    d["splits"].add(split)
    d["shards"].add(shard)
    step = meta.get("step", -1)
    if isinstance(step, int) and step > d["last"][0]:
        d["last"] = (step, meta.get("success"))


def _trajectory_row_problems(rows: dict[int, dict], seen: dict[int, dict]) -> list[str]:
    """A demos index row per trajectory against its steps' json: split, seed, length, shards, success at the end."""
    problems = []
    for t, row in sorted(rows.items()):
        d = seen.get(t)
        if d is None:
            problems.append(f"trajectory {t}: in no shard")
            continue
        got = {"split": ", ".join(sorted(d["splits"])), "seed": next(iter(d["seeds"])) if len(d["seeds"]) == 1 else
               sorted(d["seeds"], key=str), "length": d["steps"], "success": d["last"][1]}
        if "shards" in row:
            got["shards"] = sorted(d["shards"])
        for k, v in got.items():
            if k in row and row[k] != v:
                problems.append(f"trajectory {t}: the index's {k} is {row[k]!r}, its steps say {v!r}")
    problems.extend(f"trajectory {t}: in the shards, not in the index" for t in sorted(set(seen) - set(rows)))
    return problems
