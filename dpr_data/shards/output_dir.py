"""Whether an output folder may be written: empty, or an earlier build of the same kind and options (resume).

A folder built with other options is refused, naming the options that differ, unless `overwrite`; then
only what a build writes is removed (the caller's `clear`), never the user's other files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..errors import OutputError, ShardError
from .manifest import MANIFEST_NAME, Manifest, read_manifest


def config_diff(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    return ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k))


def remove_temporaries(out: Path) -> None:
    """Hidden `.NAME.tmp` files left by a killed writer, anywhere below OUT."""
    for p in out.rglob(".*.tmp"):
        p.unlink()


def prepare_output(out: Path, kind: str, config: dict, overwrite: bool, clear: Callable[[Path], None]) -> Manifest | None:
    """Returns the manifest of an earlier build of the same kind and config (to resume), else None."""
    if not out.exists():
        try:
            out.mkdir(parents=True)
        except OSError as e:  # a regular file on the way, no permission, ...
            raise OutputError(f"{out}: cannot be created: {e.strerror or e}") from None
        return None
    if not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if not any(out.iterdir()):
        return None
    if (out / MANIFEST_NAME).exists():
        try:
            old = read_manifest(out)
        except ShardError as e:
            if not overwrite:
                raise OutputError(f"{e}; pass --overwrite to rebuild {out}") from None
            old = None
        if old is not None and old.kind == kind and old.config == config:
            remove_temporaries(out)
            return old
        if not overwrite:
            what = config_diff(old.config, config) if old and old.kind == kind else f"kind {old.kind}"
            raise OutputError(f"{out}: built with other options ({what}); pass --overwrite to replace it")
    elif not overwrite:
        raise OutputError(f"{out}: not empty and holds no {MANIFEST_NAME}; choose an empty folder or pass --overwrite")
    clear(out)
    return None
