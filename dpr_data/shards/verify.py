"""`dpr-data verify OUT`: every shard re-hashed against the manifest, every sample decoded, counts checked."""

from __future__ import annotations

import hashlib
import os
import tarfile
from collections import Counter
from dataclasses import dataclass, field

from tqdm import tqdm

from ..errors import ShardError
from ..shards.decode import DecodeError, decode_member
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


def _check_sample(key: str, members: dict[str, bytes]) -> list[str]:
    problems = []
    decoded = {}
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
    try:
        index = read_index(out)
        if "key" in index.column_names:  # one row per sample (ScanNet)
            index_keys = Counter(zip(index["shard"].to_pylist(), index["key"].to_pylist()))
            counts = Counter(index["split"].to_pylist())
        else:  # one row per trajectory (demos): its length in steps
            counts = Counter()
            for split, n in zip(index["split"].to_pylist(), index["length"].to_pylist()):
                counts[split] += n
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
        n = 0
        try:
            for key, members in iter_tar_samples(path):
                n += 1
                report.problems.extend(f"{path}: {p}" for p in _check_sample(key, members))
                if index_keys is not None and index_keys[(shard.path, key)] != 1:
                    report.problems.append(f"{path}: {key}: not in index.parquet for this shard")
        except (tarfile.TarError, ValueError, OSError) as e:
            report.problems.append(f"{path}: not a readable tar after {n} samples: {e}")
        report.samples += n
        if n != shard.num_samples:
            report.problems.append(f"{path}: {n} samples, manifest says {shard.num_samples}")
        if sum(s.num_samples for s in manifest.splits[split].shards) != manifest.splits[split].num_samples:
            report.problems.append(f"{out}/manifest.json: split {split} counts do not add up")
    return report
