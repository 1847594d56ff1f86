"""Writing a task's demonstrations: split 8/1/1 by trajectory, shards, index.parquet, stats.json, manifest.

    OUT/<task>/manifest.json     kind "maniskill-demos": splits and shards as for every kind, plus task,
                                 proprio_groups [{name, start, stop}], action_dim, action_space (low, high), control_mode, robot,
                                 cameras, image_size, depth, max_episode_steps, expert, attempts, success_rate
    OUT/<task>/index.parquet     one row per trajectory: trajectory, split, seed, length, success, return,
                                 source, shards
    OUT/<task>/stats.json        mean, std, min, max of the action and of each proprio group (train split only)
    OUT/<task>/<split>/<task>-<split>-NNNNNN.tar
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..shards.index import write_index
from ..shards.manifest import INDEX_NAME, MANIFEST_NAME, Manifest, write_json_atomic, write_manifest
from ..shards.output_dir import remove_unlisted_shards
from ..shards.pack import SplitPacker
from .splits import assign_splits

KIND = "maniskill-demos"
STATS_NAME = "stats.json"
STAGING = ".staging"  # OUT/<task>/.staging: what workers finished, until the task's output is complete
INDEX_SCHEMA = pa.schema([
    ("trajectory", pa.int64()), ("split", pa.string()), ("seed", pa.int64()), ("length", pa.int32()),
    ("success", pa.bool_()), ("return", pa.float32()), ("source", pa.string()), ("shards", pa.list_(pa.string())),
])


@dataclass(frozen=True)
class StagedTrajectory:
    """A trajectory a worker has written: its samples in `tar`, its flat proprio and actions in `arrays` (npz)."""

    trajectory: int
    seed: int | None
    length: int
    success: bool
    ret: float | None  # None: the source recorded no rewards
    source: str
    tar: str
    arrays: str
    layout: dict  # proprio_groups, cameras, action_dim, action_space (low/high, when known)

    def to_json(self) -> dict:
        """The record as staged: its files by name, beside the record (found by `beside` from any working
        directory, never outside the staging folder)."""
        return {**asdict(self), "tar": Path(self.tar).name, "arrays": Path(self.arrays).name}

    def beside(self, staging: Path) -> StagedTrajectory:
        """This record with its files in `staging` (a record of an older build may hold a path: only its name
        counts)."""
        return replace(self, tar=str(staging / Path(self.tar).name), arrays=str(staging / Path(self.arrays).name))


def clear_task_output(out: Path) -> None:
    """Remove what collect/convert write in OUT/<task>, and nothing else."""
    for name in (MANIFEST_NAME, INDEX_NAME, STATS_NAME):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / STAGING, ignore_errors=True)
    for split in ("train", "val", "test"):
        shutil.rmtree(out / split, ignore_errors=True)


def shard_pattern(task: str, split: str) -> str:
    return f"{task}-{split}-%06d.tar"


def _summary(x: np.ndarray) -> dict:
    x = x.astype(np.float64)
    return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(), "max": x.max(0).tolist()}


def compute_stats(staged: list[StagedTrajectory], groups: list[dict]) -> dict:
    """Statistics over the given (train) trajectories."""
    if not staged:
        return {"num_samples": 0, "action": None, "proprio": {}}
    proprio, actions = [], []
    for st in staged:
        with np.load(st.arrays, allow_pickle=False) as z:
            proprio.append(z["proprio"])
            actions.append(z["actions"])
    p, a = np.concatenate(proprio), np.concatenate(actions)
    return {"split": "train", "num_samples": int(len(a)), "action": _summary(a),
            "proprio": {g["name"]: _summary(p[:, g["start"]:g["stop"]]) for g in groups}}


def write_task_output(out: Path, task: str, staged: list[StagedTrajectory], split_seed: int, max_samples: int,
                      max_bytes: int, manifest: Manifest) -> Manifest:
    """Pack staged trajectories (sorted by id) into OUT/<task>; the manifest is written last, complete."""
    staged = sorted(staged, key=lambda s: s.trajectory)
    splits = assign_splits(len(staged), split_seed)
    rows = []
    for split in ("train", "val", "test"):
        packer = SplitPacker(out, split, shard_pattern(task, split), max_samples, max_bytes)
        for st, sp in zip(staged, splits):
            if sp != split:
                continue
            placed = packer.add_staged(st.tar)
            rows.append({"trajectory": st.trajectory, "split": split, "seed": st.seed, "length": st.length,
                         "success": st.success, "return": st.ret, "source": st.source,
                         "shards": sorted({shard for _, shard in placed})})
        manifest.set_split(split, packer.close())
    groups = manifest.proprio_groups
    stats = compute_stats([st for st, sp in zip(staged, splits) if sp == "train"], groups)
    write_json_atomic(out / STATS_NAME, stats)
    write_index(out, pa.Table.from_pylist(sorted(rows, key=lambda r: r["trajectory"]), schema=INDEX_SCHEMA))
    remove_unlisted_shards(out, manifest)  # an earlier build's extra shards, a killed writer's temporaries
    manifest.complete = True
    write_manifest(out, manifest)
    return manifest


def save_arrays(path: Path, proprio: np.ndarray, actions: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, proprio=proprio.astype(np.float32), actions=actions.astype(np.float32))
    tmp.replace(path)


def load_staged(path: Path) -> StagedTrajectory | None:
    """The record at `path` with its files, which lie beside it (a record names them relative to itself, so a rerun
    from another working directory finds them; one of an older build may hold a path: only its name counts). None:
    no whole record, or one whose files are gone (the trajectory is staged again)."""
    try:
        st = StagedTrajectory(**json.loads(path.read_text())).beside(path.parent)
    except (OSError, ValueError, TypeError):
        return None
    return st if Path(st.tar).is_file() and Path(st.arrays).is_file() else None


def stage_trajectory(traj, trajectory_id: int, staging: Path, name: str, action_space=None,
                     depth_codec: str = "png") -> StagedTrajectory:
    """Write a trajectory's samples (tar) and arrays (npz) under `staging/name.*`, then its record
    (`name.json`, atomically, last: a record means the rest is complete)."""
    from ..shards.writer import TarFileWriter
    from .observations import flatten

    staging.mkdir(parents=True, exist_ok=True)
    tar = staging / f"{name}.tar"
    w = TarFileWriter(tar)
    try:
        for key, members in traj.samples(trajectory_id, depth_codec):
            w.add(key, members)
    except BaseException:
        w.abort()
        raise
    w.close()
    arrays = staging / f"{name}.npz"
    save_arrays(arrays, flatten(traj.proprio), traj.actions)
    rewards = traj.rewards[np.isfinite(traj.rewards)]
    layout = {"proprio_groups": traj.proprio_groups, "cameras": sorted(traj.images),
              "action_dim": int(traj.actions.shape[1]),
              "action_space": None if action_space is None else {
                  "low": np.asarray(action_space.low).reshape(-1).tolist(),
                  "high": np.asarray(action_space.high).reshape(-1).tolist()}}
    st = StagedTrajectory(trajectory_id, traj.seed, traj.length, traj.succeeded,
                          float(rewards.sum()) if len(rewards) else None,  # None: the file recorded no rewards
                          traj.source, str(tar), str(arrays), layout)
    write_json_atomic(staging / f"{name}.json", st.to_json())
    return st
