"""`dpr-data publish PATH DEST`: copy a build (shards, manifest, index, stats, card and its images) to DEST.

DEST is a local folder or any fsspec URL. Every file goes to a hidden temporary name at DEST, is read back
and its sha256 compared (shards against the manifest's records, the other files against this folder's);
only when every copy is right are they put in place. A corrupt copy is refused with one line and the
temporaries removed: what DEST held before is left as it was.

Putting them in place, as builds to stores do (shards/remote.py): a ledger (DEST/.dpr-publish.json) first
records the files this build brings and the earlier build's files it lacks (its manifest's shards, which a card's
`data_files` glob would otherwise still match); then DEST's manifest is removed, so no reader sees old metadata
over new shards while files move; the files are moved, the stale ones removed, the manifest moved last and the
ledger removed. A publish killed on the way leaves DEST without a manifest (no build, as every reader sees it);
its rerun removes the temporaries any earlier publish left (`.NAME.<8 hex>.tmp`), reads the ledger's stale list
and finishes.

`hf://datasets/OWNER/NAME` goes through huggingface_hub's HfApi.upload_folder instead (the Hub hashes
what it receives itself). ScanNet-derived builds are created as private repositories: switch gating on
in the repository's settings before sharing them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from ..errors import PublishError
from ..shards.manifest import INDEX_NAME, MANIFEST_NAME, inside, read_manifest
from ..shards.verify import sha256_file
from .card import CARD_NAME, tool_version
from .check import IMAGE_REF, check_card
from .describe import SCANNET_KIND, STATS_NAME

log = logging.getLogger(__name__)

HUB_PREFIX = "hf://datasets/"
BLOCK = 1 << 20


@dataclass
class PublishReport:
    dest: str
    files: list[str] = field(default_factory=list)
    num_bytes: int = 0


@dataclass(frozen=True)
class _File:
    rel: str  # POSIX path relative to the build folder (and to DEST)
    sha256: str  # what the copy must hash to
    expected_from: str  # "manifest" or "source", for the error message


def files_to_publish(out: Path) -> list[_File]:
    """Shards first (their sha256 from the manifest), then index, stats, manifest, the card's images, the card."""
    m = read_manifest(out)
    files = [_File(s.path, s.sha256, "manifest") for rec in m.splits.values() for s in rec.shards]
    card = out / CARD_NAME
    images = [ref for ref in IMAGE_REF.findall(card.read_text(encoding="utf-8")) if "://" not in ref]
    for ref in images:  # the card's images are published beside it: only files of the build itself
        if not inside(ref):
            raise PublishError(f"{card}: links the image {ref!r}, which is not a path inside {out}; nothing published")
    for rel in (INDEX_NAME, STATS_NAME, MANIFEST_NAME, *images, CARD_NAME):
        if (out / rel).is_file():
            files.append(_File(rel, sha256_file(out / rel), "source"))
    return files


def copy_file(src: Path, fs, dst: str) -> str:
    """Stream `src` to `dst` on the fsspec filesystem `fs`; returns the sha256 of the bytes read."""
    h = hashlib.sha256()
    with open(src, "rb") as fin, fs.open(dst, "wb") as fout:
        while chunk := fin.read(BLOCK):
            h.update(chunk)
            fout.write(chunk)
    return h.hexdigest()


def _remote_sha256(fs, path: str) -> str:
    h = hashlib.sha256()
    with fs.open(path, "rb") as f:
        while chunk := f.read(BLOCK):
            h.update(chunk)
    return h.hexdigest()


def _remove(fs, paths: list[str]) -> None:
    for p in paths:
        try:
            fs.rm(p)
        except (FileNotFoundError, OSError) as e:
            log.warning("could not remove the temporary %s: %s", p, e)


def _check_ready(out: Path) -> None:
    m = read_manifest(out)
    if not m.complete:
        raise PublishError(f"{out}: the build is not complete (rerun it to finish before publishing)")
    from ..loaders.root import ShardRoot

    bad = ShardRoot(out).damaged([s for rec in m.splits.values() for s in rec.shards])  # a stat each: before any copy
    if bad:
        raise PublishError(f"{bad[0][1]}; run `dpr-data verify {out}`; nothing published")
    problems = check_card(out)
    if problems:
        raise PublishError(f"{problems[0]} (and {len(problems) - 1} more); rewrite it with `dpr-data card {out}`"
                           if len(problems) > 1 else f"{problems[0]}; rewrite it with `dpr-data card {out}`")


def publish_fsspec(out: Path, dest: str) -> PublishReport:
    import fsspec

    try:
        fs, root = fsspec.core.url_to_fs(dest)
    except (ValueError, ImportError) as e:
        raise PublishError(f"{dest}: not a destination fsspec can open: {e}") from None
    files = files_to_publish(out)
    tag = secrets.token_hex(4)
    staged: list[tuple[str, str]] = []  # (temporary, final)
    report = PublishReport(dest)
    ledger = _read_ledger(fs, root, dest)
    _remove(fs, _temporaries(fs, root))  # of publishes killed before they finished
    try:
        for f in files:
            final = str(PurePosixPath(root) / f.rel)
            parent = str(PurePosixPath(final).parent)
            tmp = f"{parent}/.{PurePosixPath(f.rel).name}.{tag}.tmp"
            fs.makedirs(parent, exist_ok=True)
            staged.append((tmp, final))
            read = copy_file(out / f.rel, fs, tmp)
            if read != f.sha256:
                raise PublishError(f"{out / f.rel}: sha256 differs from the {f.expected_from}'s; run `dpr-data verify "
                                   f"{out}`; nothing at {dest} was replaced")
            if _remote_sha256(fs, tmp) != f.sha256:
                raise PublishError(f"{dest.rstrip('/')}/{f.rel}: the copy is corrupt (its sha256 differs from the "
                                   f"{f.expected_from}'s); nothing at {dest} was replaced")
            report.num_bytes += (out / f.rel).stat().st_size
    except BaseException:
        _remove(fs, [t for t, _ in staged])
        raise
    # every copy is verified: record what moves and what goes, take the old manifest away, move, manifest last
    brought = {f.rel for f in files}
    old = _dest_manifest(fs, root)
    stale = {s.path for rec in (old.splits.values() if old else ()) for s in rec.shards}
    # a killed publish of another build left its files (ledger "files") and what it had yet to remove ("stale")
    stale |= set(ledger.get("files", [])) | set(ledger.get("stale", []))
    stale = sorted(r for r in stale if inside(r) and r not in brought)
    _write_ledger(fs, root, {"files": sorted(brought), "stale": stale})
    manifest = str(PurePosixPath(root) / MANIFEST_NAME)
    if fs.exists(manifest):
        fs.rm(manifest)
    for tmp, final in sorted(staged, key=lambda tf: PurePosixPath(tf[1]).name == MANIFEST_NAME):
        if PurePosixPath(final).name == MANIFEST_NAME and final == manifest:
            _remove(fs, [str(PurePosixPath(root) / r) for r in stale if fs.exists(str(PurePosixPath(root) / r))])
        fs.mv(tmp, final)
        report.files.append(final)
    fs.rm(str(PurePosixPath(root) / LEDGER))
    return report


LEDGER = ".dpr-publish.json"
TEMPORARY = re.compile(r"^\..+\.[0-9a-f]{8}\.tmp$")


def _read_ledger(fs, root: str, dest: str) -> dict:
    try:
        d = json.loads(fs.cat_file(str(PurePosixPath(root) / LEDGER)))
    except FileNotFoundError:
        return {}
    except ValueError as e:
        raise PublishError(f"{dest}/{LEDGER}: not json ({e}); delete it to publish afresh") from None
    if not (isinstance(d, dict) and all(isinstance(d.get(k, []), list) for k in ("files", "stale"))
            and all(isinstance(r, str) for k in ("files", "stale") for r in d.get(k, []))):
        raise PublishError(f"{dest}/{LEDGER}: not a publish ledger (lists 'files' and 'stale' of paths); delete it "
                           "to publish afresh")
    bad = [r for r in [*d.get("files", []), *d.get("stale", [])] if not inside(r)]
    if bad:
        raise PublishError(f"{dest}/{LEDGER}: names {bad[0]!r}, not a path inside {dest}; delete it to publish afresh")
    return d


def _write_ledger(fs, root: str, d: dict) -> None:
    fs.pipe_file(str(PurePosixPath(root) / LEDGER), json.dumps(d, indent=1, sort_keys=True).encode())


def _temporaries(fs, root: str) -> list[str]:
    if not fs.isdir(root):
        return []
    return [p for p in fs.find(root) if TEMPORARY.match(PurePosixPath(p).name)]


def _dest_manifest(fs, root: str):
    """DEST's manifest (None: none, or not one of ours)."""
    from ..errors import ShardError
    from ..shards.manifest import parse_manifest

    try:
        text = fs.cat_file(str(PurePosixPath(root) / MANIFEST_NAME)).decode("utf-8", errors="replace")
        return parse_manifest(text, MANIFEST_NAME, root)
    except (FileNotFoundError, ShardError):
        return None


def publish_hub(out: Path, dest: str) -> PublishReport:
    """Upload to the Hub. Thin on purpose: not testable without network and a token."""
    from huggingface_hub import HfApi, get_token
    from huggingface_hub.errors import HfHubHTTPError

    repo_id = dest[len(HUB_PREFIX):].strip("/")
    if repo_id.count("/") != 1:
        raise PublishError(f"{dest}: expected hf://datasets/OWNER/NAME")
    token = get_token()
    if token is None:
        raise PublishError(f"{dest}: no Hugging Face token; log in with `hf auth login` or set HF_TOKEN")
    m = read_manifest(out)
    files = [f.rel for f in files_to_publish(out)]
    api = HfApi(token=token)
    try:
        api.create_repo(repo_id, repo_type="dataset", private=m.kind == SCANNET_KIND, exist_ok=True)
        api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=out, allow_patterns=files,
                          commit_message=f"dpr {tool_version()}: {m.kind} build")
    except HfHubHTTPError as e:
        raise PublishError(f"{dest}: the Hub refused the upload: {str(e).splitlines()[0]}") from None
    return PublishReport(dest, files, sum((out / f).stat().st_size for f in files))


def publish(out: str | os.PathLike, dest: str | os.PathLike) -> PublishReport:
    """Copy the build in OUT to DEST (folder, fsspec URL or hf://datasets/OWNER/NAME), after checking that the
    build is complete and its card (OUT/README.md) passes `dpr-data card --check`."""
    out, dest = Path(out), str(dest)
    _check_ready(out)
    if dest.startswith("hf://"):
        if not dest.startswith(HUB_PREFIX):
            raise PublishError(f"{dest}: only dataset repositories are published (hf://datasets/OWNER/NAME)")
        return publish_hub(out, dest)
    if "://" not in dest and Path(dest).resolve() == out.resolve():
        raise PublishError(f"{dest}: is the build folder itself")
    if "://" not in dest and Path(dest).exists() and not Path(dest).is_dir():
        raise PublishError(f"{dest}: exists and is not a folder")
    from ..storage import storage_errors

    try:
        with storage_errors(dest, PublishError):
            return publish_fsspec(out, dest)
    except OSError as e:  # a local DEST (no permission, disk full, ...): the ledger lets a rerun finish
        raise PublishError(f"{dest}: {e}; nothing already published is lost, a rerun finishes") from None
