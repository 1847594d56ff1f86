"""What a card states about a build, read from its manifest, index, stats.json and first sample.

Everything here is plain data (dicts, lists, numbers, strings) so that the front matter, the template and
`--check` all use the same numbers.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..shards.decode import DecodeError, decode_member
from ..shards.index import read_index
from ..shards.manifest import INDEX_NAME, MANIFEST_NAME, Manifest
from ..shards.verify import sha256_file
from ..shards.writer import iter_tar_samples

SCANNET_KIND = "scannet"
DEMOS_KIND = "maniskill-demos"
STATS_NAME = "stats.json"  # the same name as maniskill/output.py's; not imported, to keep cards off the simulator

# What each member of a sample holds, by kind (the "Features" table of the card).
MEMBER_DOCS = {
    SCANNET_KIND: {
        "jpg": "RGB in the depth camera's grid, at the stored size",
        "depth.png": "depth, millimetres (depth_unit 0.001 m), 0 = invalid",
        "depth.npy.zst": "depth, millimetres (depth_unit 0.001 m), 0 = invalid: a uint16 .npy compressed by zstd "
                         "(np.load(io.BytesIO(zstandard.decompress(b))))",
        "json": "scene_id, frame_index, timestamps, camera_to_world (4x4, camera to world, metres), "
                "intrinsics (3x3 at the stored size), depth_unit, width, height",
    },
    DEMOS_KIND: {
        "proprio.npy": "flat proprioception; named groups in the manifest's proprio_groups",
        "action.npy": "the expert's action in the control mode below",
        "executed_action.npy": "the action the env stepped: the expert's plus the build's action noise (DART-style "
                               "demos; replay with these)",
        "goal.npy": "goal position (world frame, metres) where the task has one",
        "json": "trajectory, step, and the episode's bookkeeping",
    },
}


@dataclass(frozen=True)
class Feature:
    """One member of a sample: its name (tar extension), how it decodes, and the Hub's feature for it."""

    name: str
    dtype: str
    shape: tuple[int, ...] | None
    hub: dict  # a dataset_info.features entry
    doc: str


def display_path(p: str | os.PathLike) -> str:
    """A path as a card shows it: exactly as the manifest records it (absolute, resolved when built), so the card,
    the manifest and `--check` from any working directory agree on where the data came from."""
    s = str(p) if hasattr(p, "protocol") else os.fspath(p)
    return s if "://" in s else Path(s).as_posix()  # a URL as it is (a Path would fold its "//")


def shard_pattern(paths: list[str]) -> list[str]:
    """Glob patterns covering a split's shard paths: `train/scannet-train-000000.tar` -> `train/scannet-train-*.tar`."""
    return sorted({re.sub(r"\d{6}\.tar$", "*.tar", p) for p in paths})


SPLIT_ORDER = ("train", "val", "test")


def ordered_splits(m: Manifest) -> list[str]:
    """train, val, test first (the manifest's JSON keeps them sorted by name), then any other split."""
    return sorted(m.splits, key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s))


def split_table(m: Manifest) -> list[dict]:
    """The splits that hold samples, with their counts and shard patterns (empty splits are left out: the Hub
    refuses a data_files pattern that matches nothing)."""
    return [{"name": name, "num_examples": rec.num_samples, "num_bytes": rec.num_bytes, "num_shards": len(rec.shards),
             "patterns": shard_pattern([s.path for s in rec.shards])}
            for name in ordered_splits(m) if (rec := m.splits[name]).num_samples > 0]


def shard_table(m: Manifest) -> list[dict]:
    return [{"split": name, **s.model_dump()} for name in ordered_splits(m) for s in m.splits[name].shards]


def file_checksums(out: Path) -> list[dict]:
    """sha256 of the build's non-shard files (manifest, index, stats), as they are now."""
    return [{"path": name, "sha256": sha256_file(out / name), "num_bytes": (out / name).stat().st_size}
            for name in (MANIFEST_NAME, INDEX_NAME, STATS_NAME) if (out / name).is_file()]


# --- features -----------------------------------------------------------------------------------------

def _hub_json_feature(name: str, value: Any) -> dict:
    if isinstance(value, bool):
        return {"name": name, "dtype": "bool"}
    if isinstance(value, int):
        return {"name": name, "dtype": "int64"}
    if isinstance(value, float):
        return {"name": name, "dtype": "float64"}
    if isinstance(value, str) or value is None:
        return {"name": name, "dtype": "string"}
    if isinstance(value, dict):
        return {"name": name, "struct": [_hub_json_feature(k, v) for k, v in value.items()]}
    if isinstance(value, list):
        inner = _hub_json_feature("item", value[0]) if value else {"dtype": "string"}
        inner.pop("name", None)
        return {"name": name, "sequence": inner.get("dtype", inner)}
    return {"name": name, "dtype": "string"}


def _feature(kind: str, ext: str, value: Any) -> Feature:
    doc = MEMBER_DOCS.get(kind, {}).get(ext, "")
    if not doc and ext.endswith(".depth.npy.zst"):  # a camera's depth, zstd-coded (collect-demos --depth-codec zstd)
        doc = (f"depth of camera {ext.split('.')[0]}, millimetres, 0 = invalid: a uint16 .npy compressed by zstd "
               "(np.load(io.BytesIO(zstandard.decompress(b))))")
    if isinstance(value, np.ndarray) and ext.rsplit(".", 1)[-1] in ("jpg", "jpeg", "png"):
        if not doc:
            doc = ("depth of camera " if ext.endswith("depth.png") else "RGB of camera ") + ext.split(".")[0]
            doc += ", millimetres, 0 = invalid" if ext.endswith("depth.png") else ""
        return Feature(ext, str(value.dtype), tuple(value.shape), {"name": ext, "dtype": "image"}, doc)
    if isinstance(value, np.ndarray):
        dt = str(value.dtype)
        if value.ndim == 0:
            hub = {"name": ext, "dtype": dt}
        elif value.ndim == 1:
            hub = {"name": ext, "sequence": dt, "length": int(value.shape[0])}
        else:
            hub = {"name": ext, "dtype": {f"array{value.ndim}_d": {"shape": list(value.shape), "dtype": dt}}}
        return Feature(ext, dt, tuple(value.shape), hub, doc)
    if isinstance(value, dict):
        return Feature(ext, "object", None, _hub_json_feature(ext, value), doc or ", ".join(value))
    return Feature(ext, type(value).__name__, None, {"name": ext, "dtype": "string"}, doc)


def sample_features(out: Path, m: Manifest) -> tuple[str | None, list[Feature]]:
    """The key and the members of the build's first sample, decoded with the loaders' own decoders."""
    for rec in m.splits.values():
        for shard in rec.shards:
            for key, members in iter_tar_samples(out / shard.path):
                feats = []
                for ext, data in members.items():
                    try:
                        feats.append(_feature(m.kind, ext, decode_member(ext, data)))
                    except DecodeError:
                        feats.append(Feature(ext, "bytes", None, {"name": ext, "dtype": "binary"}, "undecodable"))
                return key, feats
    return None, []


# --- the command --------------------------------------------------------------------------------------

def _config_class(kind: str, config: dict):
    if kind == SCANNET_KIND:
        from ..scannet.config import BuildScanNetConfig

        return "build-scannet", BuildScanNetConfig
    if kind == DEMOS_KIND and "task" in config:
        from ..maniskill.config import CollectDemosConfig

        return "collect-demos", CollectDemosConfig
    if kind == DEMOS_KIND and "file" in config:
        from ..maniskill.config import ConvertDemosConfig

        return "convert-demos", ConvertDemosConfig
    return None, None


def _arg(value: Any) -> str:
    return shlex.quote(display_path(value) if isinstance(value, str) and os.path.isabs(value) else str(value))


def _command_order(cls) -> list:
    """The config's fields in the order a command spells them: a demos command's own options first (its task or
    file, then --out), the shared output options (DemosOutput's) after them, as cards have always printed it
    (card --check compares the words in order)."""
    from ..maniskill.config import DemosOutput

    fields = dataclasses.fields(cls)
    if not issubclass(cls, DemosOutput):
        return list(fields)
    shared = {f.name for f in dataclasses.fields(DemosOutput)}
    own = [f for f in fields if f.name not in shared]
    rest = [f for f in fields if f.name in shared]
    return own[:1] + [f for f in rest if f.name == "out"] + own[1:] + [f for f in rest if f.name != "out"]


def equivalent_command(m: Manifest, out: Path) -> str | None:
    """The `dpr-data` command that rebuilds exactly this output: every option of the manifest's resolved config
    spelled out (defaults included, so the command does not change meaning when a default does)."""
    sub, cls = _config_class(m.kind, m.config)
    if cls is None:
        return None
    cfg_out = out.parent if m.kind == DEMOS_KIND else out  # demos go to OUT/<task>
    words = ["dpr-data", sub]
    for f in _command_order(cls):
        value = m.config.get(f.name, cfg_out.as_posix() if f.name == "out" else None)
        if value is None or (f.name not in m.config and f.name != "out"):
            continue
        flag = "--" + f.name.replace("_", "-")
        if "Positional" in str(f.type):
            words.append(_arg(value))
        elif isinstance(value, bool):
            words.append(flag if value else f"--no-{f.name.replace('_', '-')}")
        elif isinstance(value, list):
            words += [flag, *map(_arg, value)]
        else:
            words += [flag, _arg(value)]
    return " ".join(words)


def seeds(m: Manifest) -> dict[str, int]:
    return {k: v for k, v in m.config.items() if k == "seed" or k.endswith("_seed")}


# --- statistics ---------------------------------------------------------------------------------------

def scannet_stats(out: Path, m: Manifest) -> dict:
    """Scenes, frames read/written, drops by reason, and depth statistics per split from index.parquet."""
    drops = Counter()
    for s in m.scenes.values():
        drops.update(s.dropped)
    status = Counter(s.status for s in m.scenes.values())
    per_split = []
    index = read_index(out)
    splits = np.asarray(index["split"].to_pylist(), dtype=object)
    for split in split_table(m):
        rows = splits == split["name"]
        col = {c: index[c].to_numpy(zero_copy_only=False)[rows].astype(np.float64)
               for c in ("depth_valid_fraction", "depth_min_m", "depth_max_m", "depth_mean_m")}
        scenes = [k for k, v in m.scenes.items() if v.split == split["name"]]
        per_split.append({
            "name": split["name"], "scenes": len(scenes), "frames": int(rows.sum()),
            "frames_read": sum(m.scenes[k].frames_read for k in scenes),
            "valid_fraction": float(col["depth_valid_fraction"].mean()) if rows.any() else float("nan"),
            "depth_mean_m": float(col["depth_mean_m"].mean()) if rows.any() else float("nan"),
            "depth_min_m": float(col["depth_min_m"].min()) if rows.any() else float("nan"),
            "depth_max_m": float(col["depth_max_m"].max()) if rows.any() else float("nan"),
        })
    return {
        "scenes": len(m.scenes), "scene_status": dict(sorted(status.items())),
        "frames_read": sum(s.frames_read for s in m.scenes.values()),
        "frames_written": sum(s.frames_written for s in m.scenes.values()),
        "drops": dict(sorted(drops.items())), "per_split": per_split,
        "errors": {k: s.error for k, s in m.scenes.items() if s.status == "error"}, "skipped": dict(m.skipped),
    }


def demos_stats(out: Path, m: Manifest) -> dict:
    """Trajectories and success per split (index.parquet), action and proprio statistics (stats.json)."""
    extra = m.model_extra or {}
    index = read_index(out)
    rows = index.to_pylist()
    per_split = []
    for split in split_table(m):
        trajs = [r for r in rows if r["split"] == split["name"]]
        per_split.append({"name": split["name"], "trajectories": len(trajs), "steps": sum(r["length"] for r in trajs),
                          "successes": sum(bool(r["success"]) for r in trajs),
                          "mean_length": float(np.mean([r["length"] for r in trajs])) if trajs else float("nan")})
    stats_path = out / STATS_NAME
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    action = stats.get("action") or {}
    action_rows = [{"dim": i, **{k: action[k][i] for k in ("mean", "std", "min", "max")}}
                   for i in range(len(action.get("mean", [])))]
    proprio_rows = [{"name": g, "dims": len(s["mean"]), **{k: s[k] for k in ("mean", "std", "min", "max")}}
                    for g, s in (stats.get("proprio") or {}).items()]
    return {
        "task": extra.get("task"), "expert": extra.get("expert"), "source": extra.get("source"),
        "control_mode": extra.get("control_mode"), "cameras": extra.get("cameras", []),
        "image_size": extra.get("image_size"), "depth": extra.get("depth"),
        "max_episode_steps": extra.get("max_episode_steps"), "attempts": extra.get("attempts"),
        "trajectories": extra.get("trajectories"), "successes": extra.get("successes"),
        "success_rate": extra.get("success_rate"), "planner_success_rate": extra.get("planner_success_rate"),
        "action_noise": extra.get("action_noise"), "action_dim": extra.get("action_dim"), "proprio_groups": extra.get("proprio_groups", []),
        "stats_split": stats.get("split"), "stats_samples": stats.get("num_samples"),
        "action": action_rows, "proprio": proprio_rows, "per_split": per_split,
    }
