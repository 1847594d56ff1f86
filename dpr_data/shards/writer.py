"""Deterministic, atomic tar shards: the one writer for every kind of shard this project makes.

- Members get fixed metadata (mtime 0, uid/gid 0, no user names, mode 0444) and are written in the order
  given, so the same samples give byte-identical shards on any machine and any number of workers
  (webdataset's own TarWriter stamps wall-clock mtimes).
- A shard is written under a hidden temporary name and renamed only when complete, so no partial shard is
  ever visible under its final name. Its sha256 is computed while writing.
- Sample keys contain no dots: webdataset and tools like it split `key.ext` at a dot.
"""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

BLOCK = tarfile.BLOCKSIZE
RECORD = tarfile.RECORDSIZE


@dataclass(frozen=True)
class ShardInfo:
    """A finished shard. `path` is as given to the writer (callers make it relative to their output)."""

    path: Path
    num_samples: int
    num_bytes: int
    sha256: str


class _HashingFile(io.RawIOBase):
    """A write-only file that hashes and counts what passes through it."""

    def __init__(self, f):
        self._f = f
        self.sha = hashlib.sha256()
        self.size = 0

    def writable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.size

    def write(self, b) -> int:
        self._f.write(b)
        self.sha.update(b)
        self.size += len(b)
        return len(b)


def tmp_path_for(path: Path) -> Path:
    """Where a file is written before it is renamed to `path`: hidden, in the same folder."""
    return path.with_name(f".{path.name}.tmp")


def sample_tar_bytes(members: Mapping[str, bytes]) -> int:
    """Bytes a sample adds to a tar: a 512-byte header per member plus its data padded to 512."""
    return sum(BLOCK + -(-len(d) // BLOCK) * BLOCK for d in members.values())


def finished_tar_bytes(written: int) -> int:
    """Size of a tar once closed: two zero end blocks, then padding to tarfile's 10 KiB record size."""
    return -(-(written + 2 * BLOCK) // RECORD) * RECORD


def check_key(key: str) -> None:
    if not key or "." in key or key.startswith("/"):
        raise ValueError(f"bad sample key {key!r}: keys are relative paths with no dot")


class TarFileWriter:
    """Writes one tar file atomically. `close()` renames it into place and returns its ShardInfo."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = tmp_path_for(self.path)
        self._raw = open(self._tmp, "wb")
        self._file = _HashingFile(self._raw)
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.USTAR_FORMAT)
        self.num_samples = 0

    @property
    def num_bytes(self) -> int:
        """Bytes written so far (without the end-of-archive blocks)."""
        return self._file.size

    def add(self, key: str, members: Mapping[str, bytes]) -> None:
        """Append one sample: a member `key.ext` for each (ext, data), in the mapping's order."""
        check_key(key)
        for ext, data in members.items():
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size = len(data)
            info.mtime = 0
            info.mode = 0o444
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            self._tar.addfile(info, io.BytesIO(data))
        self.num_samples += 1

    def close(self) -> ShardInfo:
        self._tar.close()
        self._raw.flush()
        os.fsync(self._raw.fileno())
        self._raw.close()
        os.replace(self._tmp, self.path)
        return ShardInfo(self.path, self.num_samples, self._file.size, self._file.sha.hexdigest())

    def abort(self) -> None:
        """Drop the temporary file; nothing appears under the final name."""
        self._raw.close()
        self._tmp.unlink(missing_ok=True)


class ShardWriter:
    """Rolls samples into `directory/pattern % i` shards capped by samples and bytes.

    The byte cap counts the tar as written (headers and padding included); a sample larger than the cap
    gets a shard of its own.
    """

    def __init__(self, directory: str | os.PathLike, pattern: str, max_samples: int, max_bytes: int):
        if max_samples < 1 or max_bytes < 1:
            raise ValueError("shard caps must be positive")
        self.directory = Path(directory)
        self.pattern = pattern
        self.max_samples = max_samples
        self.max_bytes = max_bytes
        self.shards: list[ShardInfo] = []
        self._current: TarFileWriter | None = None

    def add(self, key: str, members: Mapping[str, bytes]) -> Path:
        """Add a sample; returns the path of the shard it lands in."""
        size = sample_tar_bytes(members)
        cur = self._current
        if cur is not None and (
            cur.num_samples >= self.max_samples or finished_tar_bytes(cur.num_bytes + size) > self.max_bytes
        ):
            self._finish()
            cur = None
        if cur is None:
            cur = self._current = TarFileWriter(self.directory / (self.pattern % len(self.shards)))
        cur.add(key, members)
        return cur.path

    def _finish(self) -> None:
        if self._current is not None:
            self.shards.append(self._current.close())
            self._current = None

    def close(self) -> list[ShardInfo]:
        self._finish()
        return self.shards

    def abort(self) -> None:
        if self._current is not None:
            self._current.abort()
            self._current = None


def iter_tar_samples(path: str | os.PathLike) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Read back samples (key, {ext: data}) from a tar this module wrote, in order (a local path or a UPath)."""
    with path.open("rb") if hasattr(path, "protocol") else open(path, "rb") as f, \
            tarfile.open(fileobj=f, mode="r:") as tar:
        key, members = None, {}
        for info in tar:
            if not info.isfile():
                continue
            base = info.name.rsplit("/", 1)
            stem, ext = base[-1].split(".", 1)
            k = f"{base[0]}/{stem}" if len(base) == 2 else stem
            if k != key:
                if key is not None:
                    yield key, members
                key, members = k, {}
            members[ext] = tar.extractfile(info).read()
        if key is not None:
            yield key, members

