"""Where a loader reads a dpr-data output from: a local folder or any fsspec URL.

    ShardRoot("/data/scannet-shards")            # a local folder (plain open, seekable tars)
    ShardRoot("file:///data/scannet-shards")     # the same through fsspec
    ShardRoot("s3://bucket/scannet-shards")      # any fsspec filesystem whose package is installed (s3fs, gcsfs,
                                                 # http(s), memory://, ...); it must be picklable for workers
Tars are opened as file objects, so a span that starts inside a shard seeks past the members it skips.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO

from ..errors import DprDataError
from ..shards.manifest import MANIFEST_NAME, Manifest, parse_manifest
from ..storage import location  # noqa: F401  (re-exported: loaders.root.location)

KINDS = {"scannet": "ScanNet shards (dpr-data build-scannet)",
         "maniskill-demos": "ManiSkill demos (dpr-data collect-demos / convert-demos)"}


def check_kind(manifest, kind: str | None, root) -> None:
    """One DataError line unless the build is of `kind` (None: any): checked before a trainer creates anything."""
    if kind is not None and manifest.kind != kind:
        got = KINDS.get(manifest.kind, f"a {manifest.kind!r} build")
        raise DprDataError(f"{root}: holds {got}, not {KINDS.get(kind, kind)}")


def check_complete(manifest, root) -> None:
    """One DataError line for a build that has not finished (its manifest says so): its splits may be empty or
    partial, which a loader would otherwise report as a symptom ("no shards for split 'train'")."""
    if not manifest.complete:
        raise DprDataError(f"{root}: an unfinished build (its manifest says complete: false); rerun the command that "
                           "made it to finish it")


class ShardRoot:
    def __init__(self, path: str | os.PathLike | ShardRoot):
        if isinstance(path, ShardRoot):
            self.url, self.fs, self.base = path.url, path.fs, path.base
            return
        self.url = os.fspath(path)
        if "://" in self.url:
            import fsspec

            try:
                self.fs, self.base = fsspec.core.url_to_fs(self.url)
            except (ImportError, ValueError) as e:  # an unknown protocol, or its package missing
                raise ValueError(f"{self.url}: cannot open this URL with fsspec: {e}") from None
            self.base = self.base.rstrip("/")
        else:
            self.fs, self.base = None, self.url

    def where(self, rel: str) -> str:
        """rel's location, for messages."""
        return f"{self.url.rstrip('/')}/{rel}" if self.fs is not None else str(Path(self.base) / rel)

    def open(self, rel: str) -> IO[bytes]:
        if self.fs is None:
            return open(Path(self.base) / rel, "rb")
        return self.fs.open(f"{self.base}/{rel}", "rb")

    def read_text(self, rel: str) -> str:
        with self.open(rel) as f:
            return f.read().decode("utf-8")

    def read_json(self, rel: str):
        return json.loads(self.read_text(rel))

    def sizes(self, rels: list[str]) -> list[int | None]:
        """Each file's size in bytes (None: missing; UNKNOWN_SIZE: a store that does not say, as an HTTP server
        without Content-Length), one stat per file."""
        if self.fs is not None:
            out: list[int | None] = []
            for rel in rels:
                try:
                    size = self.fs.size(f"{self.base}/{rel}")
                except FileNotFoundError:
                    size = None
                else:
                    size = UNKNOWN_SIZE if size is None else int(size)
                out.append(size)
            return out
        return [os.stat(p).st_size if os.path.isfile(p) else None for p in (Path(self.base) / r for r in rels)]

    def damaged(self, shards) -> list[tuple[object, str]]:
        """The manifest's shard records whose file is missing or of another size than the manifest says (cut short,
        grown or replaced), each with why, in one stat per shard: found before a loader plans an epoch, so their
        samples are left out and counted rather than made up for by reading others twice."""
        bad = []
        for rec, size in zip(shards, self.sizes([r.path for r in shards])):
            if size is None:
                bad.append((rec, f"{self.where(rec.path)}: missing (the manifest lists it with {rec.num_samples} samples)"))
            elif size != rec.num_bytes and size != UNKNOWN_SIZE:  # unknown: a cut is found while reading (ShortShard)
                bad.append((rec, f"{self.where(rec.path)}: {size} bytes, the manifest says {rec.num_bytes} (cut short or "
                                 f"replaced; its {rec.num_samples} samples are not read)"))
        return bad

    def manifest(self) -> Manifest:
        try:
            text = self.read_text(MANIFEST_NAME)
        except FileNotFoundError:
            text = None
        return parse_manifest(text, self.where(MANIFEST_NAME), self.url)

    def __str__(self) -> str:
        return self.url

    def __truediv__(self, rel: str) -> str:  # root / "train/x.tar" in messages
        return self.where(rel)


UNKNOWN_SIZE = -1  # ShardRoot.sizes of a file whose store gives no size


def fingerprint(manifest: Manifest) -> str:
    """The identity of a build's data: SHA-256 over its kind and every shard's (split, path, samples, sha256). A run
    records it and a resume over data rebuilt under it is refused (the schedule and the samples seen would change)."""
    import hashlib

    shards = sorted((split, s.path, s.num_samples, s.sha256) for split, rec in manifest.splits.items() for s in rec.shards)
    return hashlib.sha256(json.dumps([manifest.kind, shards]).encode()).hexdigest()


def rebuilt(before: Manifest, now: Manifest) -> str | None:
    """None when `now` holds the same data as `before`, else what changed, for a message."""
    if fingerprint(before) == fingerprint(now):
        return None
    a = {(sp, s.path): s.sha256 for sp, r in before.splits.items() for s in r.shards}
    b = {(sp, s.path): s.sha256 for sp, r in now.splits.items() for s in r.shards}
    changed = sum(a[k] != b[k] for k in a.keys() & b.keys())
    return (f"{changed} of its shards changed, {len(a.keys() - b.keys())} removed, {len(b.keys() - a.keys())} added "
            f"since the run began")

