"""The manifest: one JSON format for every kind of shard output, told apart by `kind`.

    OUT/manifest.json  {format, format_version, kind, tool_version, complete, config,
                        splits: {name: {num_samples, num_bytes, shards: [{path, num_samples, num_bytes, sha256}]}},
                        scenes: {id: {split, frames_read, frames_written, dropped, status, error}},
                        skipped: {id: reason}, ...kind-specific fields}

Paths are relative to OUT. Written atomically (temporary file + rename), so a reader never sees half a
manifest; `complete` is false while a build is under way or after it stopped early.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .. import __version__
from ..errors import OutputError, ShardError

FORMAT = "dpr-shards"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
INDEX_NAME = "index.parquet"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


def inside(rel: str) -> bool:
    """Whether `rel` (a path read from a manifest, index or ledger) names a file inside its build: relative, POSIX,
    no `..`, `.` or empty part, no drive, scheme or backslash. Anything else is refused where it is read, so no
    command reads, writes or removes outside the build a manifest describes."""
    return (isinstance(rel, str) and bool(rel) and not rel.startswith("/") and "\\" not in rel and ":" not in rel
            and "\0" not in rel and all(part not in ("", ".", "..") for part in rel.split("/")))


class ShardRecord(_Model):
    path: str
    num_samples: int = Field(ge=0)
    num_bytes: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")

    @field_validator("path")
    @classmethod
    def _inside_the_build(cls, v: str) -> str:
        if not inside(v):
            raise ValueError(f"{v!r} is not a path inside the build (relative, without '..')")
        return v


class SplitRecord(_Model):
    num_samples: int = 0
    num_bytes: int = 0
    shards: list[ShardRecord] = []


class SceneRecord(_Model):
    split: str
    frames_read: int = 0
    frames_written: int = 0
    dropped: dict[str, int] = {}
    status: Literal["ok", "error", "pending"] = "pending"
    error: str | None = None


class Manifest(BaseModel):
    """Common fields; each kind adds its own at the top level (ManiSkill: task, proprio_groups, ...)."""

    model_config = ConfigDict(extra="allow")

    format: Literal["dpr-shards"] = FORMAT
    format_version: int = FORMAT_VERSION
    kind: str
    tool_version: str = __version__
    complete: bool = False
    config: dict[str, Any]
    splits: dict[str, SplitRecord] = {}
    scenes: dict[str, SceneRecord] = {}
    skipped: dict[str, str] = {}

    def set_split(self, name: str, shards: list[ShardRecord]) -> None:
        self.splits[name] = SplitRecord(
            num_samples=sum(s.num_samples for s in shards),
            num_bytes=sum(s.num_bytes for s in shards),
            shards=shards,
        )


STATE_ONLY = "a state-only demos build (collect-demos --no-cameras)"


def state_only(extra: dict | Manifest) -> bool:
    """Whether a build (its manifest, or the manifest's extra fields) is a demos build without camera images: its
    manifest names its cameras, and there are none (a ScanNet build names none and holds images)."""
    if isinstance(extra, Manifest):
        extra = extra.model_extra or {}
    return "cameras" in extra and not extra["cameras"]


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to a hidden temporary file, fsync it, then rename it over `path`."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_manifest(out: Path, manifest: Manifest) -> None:
    write_json_atomic(Path(out) / MANIFEST_NAME, manifest.model_dump(mode="json"))


def read_manifest(out: str | os.PathLike) -> Manifest:
    """Read and validate OUT/manifest.json; one-line ShardError naming the file on anything wrong."""
    from ..storage import as_path

    path = as_path(out, ShardError) / MANIFEST_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        text = None
    except (OSError, UnicodeDecodeError) as e:
        raise ShardError(f"{path}: not readable: {e}") from None
    return parse_manifest(text, str(path), str(out))


def parse_manifest(text: str | None, path: str, out: str) -> Manifest:
    """Validate a manifest's text (None: the file is missing), read from `path` of the output `out`."""
    if text is None:
        raise ShardError(f"{path}: missing (is {out} a dpr-data output?)")
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ShardError(f"{path}: not readable JSON: {e}") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise ShardError(f"{path}: not a {FORMAT} manifest")
    if raw.get("format_version") != FORMAT_VERSION:
        raise ShardError(f"{path}: format_version {raw.get('format_version')}, this tool reads {FORMAT_VERSION}")
    try:
        return Manifest.model_validate(raw)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        raise ShardError(f"{path}: invalid field '{where}': {err['msg']}") from None


# Options added after builds were made, left out of a build's options while at their default (so earlier builds
# still resume): an absent one is shown as its default.
LATER_DEFAULTS = {"depth_codec": "png"}

# Experts named two ways: the dpr.experts loaders `dapg` and `rlpd` (the earlier names of `rl`) load any
# `dpr-train rl` run as `rl` does, so demos collected with --expert dapg:RUN are the build --expert rl:RUN makes.
RL_EXPERT_ALIASES = re.compile(r"^(?:dapg|rlpd):")


def comparable_config(config: dict) -> dict:
    """A build's options as two builds are compared: an expert named by an alias as the name it stands for."""
    expert = config.get("expert")
    if isinstance(expert, str) and RL_EXPERT_ALIASES.match(expert):
        return {**config, "expert": RL_EXPERT_ALIASES.sub("rl:", expert)}
    return config


def same_build(old: Manifest | None, kind: str, config: dict) -> bool:
    """Whether `old` (a manifest, or None) is a build of `kind` made with the options `config`."""
    return old is not None and old.kind == kind and comparable_config(old.config) == comparable_config(config)


def config_diff(old: dict, new: dict) -> str:
    """The options that differ; one absent from a config shows as "(not set)" (collect-demos leaves cameras out
    of a camera build's options, and the camera options out of a state-only one's), or as its default for the
    options of LATER_DEFAULTS."""
    keys = sorted(set(old) | set(new))
    a, b = comparable_config(old), comparable_config(new)

    def show(d: dict, k: str) -> str:
        if k in d:
            return repr(d[k])
        return f"{LATER_DEFAULTS[k]!r} (the default)" if k in LATER_DEFAULTS else "(not set)"

    return ", ".join(f"{k}: {show(old, k)} -> {show(new, k)}" for k in keys if a.get(k, ...) != b.get(k, ...))


def refuse_other_build(where, old: Manifest | None, kind: str, config: dict) -> None:
    """An OutputError naming what differs when the build at `where` (its manifest `old`) is of another kind or
    was made with other options than `config`; nothing when it is the same build. The one refusal of a folder and
    of a store."""
    if same_build(old, kind, config):
        return
    what = config_diff(old.config, config) if old is not None and old.kind == kind else \
        f"kind {old.kind}" if old is not None else "unreadable manifest"
    raise OutputError(f"{where}: built with other options ({what}); pass --overwrite to replace it")
