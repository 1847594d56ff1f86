"""Whether an output folder may be written: empty, or an earlier build of the same kind and options (resume).

A folder built with other options is refused, naming the options that differ, unless `overwrite`; then
only what a build writes is removed (the caller's `clear`), never the user's other files.

`--overwrite` of a different build never destroys it before the new one has succeeded (`begin_output` /
`commit_output`): the new build is made in a staging folder inside OUT (`OUT/.overwrite/`), resumable there,
and swapped in only once complete. A failed or interrupted overwrite leaves the previous build byte-identical;
a swap interrupted at any point is finished by the next run.

OUT may be a URL (s3://, gs://, memory://, ...): the build is then made in a local work folder and published
to the store when complete (dpr_data.shards.remote); `begin_output` checks the store before anything is built.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable

from ..errors import OutputError, ShardError
from ..storage import is_url
from .manifest import MANIFEST_NAME, Manifest, read_manifest, refuse_other_build, same_build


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
        if same_build(old, kind, config):
            remove_temporaries(out)
            return old
        if not overwrite:
            refuse_other_build(out, old, kind, config)
    elif not overwrite:
        raise OutputError(f"{out}: not empty and holds no {MANIFEST_NAME}; choose an empty folder or pass --overwrite")
    clear(out)
    return None


OVERWRITE = ".overwrite"  # inside OUT: the same filesystem (renames), no write access needed above OUT
SWAPPING, CLEARED = ".swapping", ".cleared"  # markers in the staging folder: a swap begun, the old build removed


def overwrite_staging(out: Path) -> Path:
    """Where an --overwrite builds before it replaces OUT's build: a hidden folder inside OUT, which no build's
    `clear` touches (the user's other files in OUT stay too)."""
    return Path(out).absolute() / OVERWRITE


def begin_output(out, kind: str, config: dict, overwrite: bool,
                 clear: Callable[[Path], None]) -> tuple[Manifest | None, Path]:
    """(manifest of an earlier build to resume or None, the folder to build in). That folder is OUT itself, or,
    when --overwrite would replace a different build, the staging folder (see the module doc); pass it to
    commit_output once the build is complete."""
    if is_url(out):  # checked (reachable, writable, nothing else there) before anything is built, then built locally
        from .remote import RemoteOutput

        remote = RemoteOutput(out)
        remote.preflight(kind, config, overwrite)
        return begin_output(remote.work, kind, config, False, clear)
    out = Path(out)
    stage = overwrite_staging(out)
    if stage.is_dir():
        if (stage / SWAPPING).exists():  # killed during a swap: finish it first, whatever this run's options
            commit_output(stage, out, clear)
        else:
            try:
                staged = read_manifest(stage)
            except ShardError:
                staged = None
            if same_build(staged, kind, config):
                if staged.complete:  # complete, killed before its swap began
                    commit_output(stage, out, clear)
                    return prepare_output(out, kind, config, False, clear), out
                return prepare_output(stage, kind, config, True, clear), stage  # resume the staged build
            shutil.rmtree(stage)  # a staged build of other options, never swapped in: superseded
    if overwrite and out.is_dir() and (out / MANIFEST_NAME).exists():
        try:
            old = read_manifest(out)
        except ShardError:
            old = None
        if not same_build(old, kind, config):
            return prepare_output(stage, kind, config, True, clear), stage
    return prepare_output(out, kind, config, overwrite, clear), out


def commit_output(target: Path, out, clear: Callable[[Path], None]) -> None:
    """Swap a complete staged build into OUT (nothing to do when it was built in OUT itself). Restartable at any
    point: a marker says the swap has begun (a rerun finishes it), the previous build's files are removed (only
    what a build writes: `clear`, repeated until a second marker says it is done, so no stale shard survives), then
    the new files are moved in with the manifest last and the staging folder removed."""
    if is_url(out):  # complete in the local work folder: published to the store (the manifest last)
        from .remote import RemoteOutput

        remote = RemoteOutput(out)
        commit_output(target, remote.work, clear)
        remote.publish()
        return
    target, out = Path(target), Path(out)
    if target.absolute() == out.absolute():
        return
    (target / SWAPPING).touch()
    if not (target / CLEARED).exists():
        clear(out)
        (target / CLEARED).touch()
    markers = {target / SWAPPING, target / CLEARED}
    files = sorted((p for p in target.rglob("*") if p.is_file() and p not in markers),
                   key=lambda p: (p.parent == target and p.name == MANIFEST_NAME, str(p)))
    for p in files:
        dst = out / p.relative_to(target)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(p, dst)
    shutil.rmtree(target)


def remove_unlisted_shards(out: Path, manifest: Manifest) -> list[Path]:
    """Remove from OUT's split folders every shard the manifest does not list (an earlier build's, of the same
    options, that this one no longer writes) and every hidden temporary (`.NAME.tmp`: a writer killed before its
    rename), so the folder holds exactly the build; called with every writer closed. Returns what it removed."""
    listed = {s.path for rec in manifest.splits.values() for s in rec.shards}
    gone = []
    for split in manifest.splits:
        folder = Path(out) / split
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            rel = p.relative_to(out).as_posix()
            stale_shard = p.suffix == ".tar" and rel not in listed
            if p.is_file() and (stale_shard or (p.name.startswith(".") and p.name.endswith(".tmp"))):
                p.unlink()
                gone.append(p)
    return gone

