"""OUT/index.parquet: one row per sample, for filtering and statistics without opening a shard.

Columns common to every kind: `key`, `split`, `shard` (path relative to OUT). Each kind adds its own
(ScanNet: scene, frame, camera_to_world, depth statistics; see scannet/frames.py).
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import ShardError
from ..storage import as_path, is_url
from .manifest import INDEX_NAME


def write_index(out: str | os.PathLike, table: pa.Table) -> Path:
    """Write the table atomically as OUT/index.parquet (zstd; deterministic: no timestamps are written)."""
    path = Path(out) / INDEX_NAME
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)
    return path


def read_index(out: str | os.PathLike) -> pa.Table:
    path = as_path(out, ShardError) / INDEX_NAME
    try:
        if is_url(path):  # pyarrow reads a file object from any store
            with path.open("rb") as f:
                return pq.read_table(f)
        return pq.read_table(path)
    except FileNotFoundError:
        raise ShardError(f"{path}: missing") from None
    except (OSError, pa.ArrowInvalid) as e:
        raise ShardError(f"{path}: not a readable parquet file: {' '.join(str(e).split())}") from None
