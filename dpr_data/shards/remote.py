"""A builder's OUT on a store (s3://, gs://, memory://, ... any fsspec URL): built locally, published when complete.

A build is made, resumed and checked exactly as for a local OUT, in a work folder on this machine
(`$DPR_WORK_DIR`, default `~/.cache/dpr/outputs`, one folder per URL), so the engines, the resume bookkeeping
and the --overwrite staging are the same code. Before anything is built the store is checked: reachable with
these credentials, writable (a probe object written and removed), and holding nothing that would be replaced
without --overwrite (another build's manifest, or other files). Once the local build is complete it is
published:

1. every file goes to a hidden temporary name beside its final one (`.NAME.<sha12>.tmp`), its sha256 computed
   while it is read and compared with the manifest's (shards) or the local file's;
2. only when every file is there: the store's old manifest is removed (when it is not this build's), each
   temporary is moved into place (a rename where the store has one, copy-then-delete where it has not), the old
   build's shards that the new one does not have are removed, and the manifest goes last.

A publish killed at any point is finished by a rerun: a ledger beside the work folder (`<hash>.published.json`,
written before the first upload) records each temporary sent and checked (not sent again), each file moved into
place, and the previous build's shards still to remove; a store without a manifest holds no build as far as
every reader is concerned. Until step 2 the store's previous content is untouched.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from ..errors import OutputError, ShardError
from ..storage import as_path, location, storage_errors
from .manifest import (
    MANIFEST_NAME,
    Manifest,
    inside,
    parse_manifest,
    read_manifest,
    refuse_other_build,
    same_build,
    write_json_atomic,
)
from .verify import sha256_file

PROBE = ".dpr-write-probe"
BLOCK = 1 << 20


def work_root() -> Path:
    return Path(os.environ.get("DPR_WORK_DIR") or Path.home() / ".cache" / "dpr" / "outputs").expanduser()


class RemoteOutput:
    """OUT at `url`; `work` is the local folder it is built in."""

    def __init__(self, url):
        self.path = as_path(url, OutputError)
        self.url = str(url).rstrip("/")
        key = hashlib.sha256(location(self.url).encode()).hexdigest()[:16]
        self.work = work_root() / key
        self.ledger_path = work_root() / f"{key}.published.json"
        with self._errors():  # the store's package missing, a bad option in the URL
            self.fs, self.root = self.path.fs, self.path.path.rstrip("/")

    def _errors(self, what: str = ""):
        return storage_errors(self.url, OutputError, what)

    def remote_manifest(self, overwrite: bool = True) -> Manifest | None:
        """The store's manifest; None when there is none (or, with `overwrite`, when it is not one of ours)."""
        with self._errors("cannot read"):
            try:
                text = self.fs.cat_file(f"{self.root}/{MANIFEST_NAME}").decode("utf-8", errors="replace")
            except FileNotFoundError:
                return None
        try:
            return parse_manifest(text, f"{self.url}/{MANIFEST_NAME}", self.url)
        except ShardError as e:
            if overwrite:
                return None
            raise OutputError(f"{e}; pass --overwrite to replace it") from None

    def preflight(self, kind: str, config: dict, overwrite: bool) -> None:
        """Refuse, before anything is built, a store that cannot be written or that holds something else."""
        with self._errors("cannot list"):
            listed = self.fs.ls(self.root, detail=False) if self.fs.isdir(self.root) else []
        old = self.remote_manifest(overwrite)
        if old is not None and not overwrite:
            refuse_other_build(self.url, old, kind, config)
        ours = {f"{self.root}/{MANIFEST_NAME}", f"{self.root}/{PROBE}"}
        others = [p for p in listed if p.rstrip("/") not in ours and not _hidden(p)]
        ledger = self._ledger()
        if old is None and others and not overwrite and ledger["done"]:  # not a publish of ours cut short
            raise OutputError(f"{self.url}: not empty and holds no {MANIFEST_NAME}; choose an empty location or pass "
                              f"--overwrite")
        with self._errors("cannot write (a probe object)"):
            self.fs.pipe_file(f"{self.root}/{PROBE}", b"")
            self.fs.rm_file(f"{self.root}/{PROBE}")
        if old is not None and not same_build(old, kind, config):  # --overwrite: this build may replace it
            ledger["replace"] = _manifest_id(old)
            self._record(ledger)
        if self.work.exists():  # the local copy of another build for this URL (or a half-removed one): only a cache
            try:
                local = read_manifest(self.work)
            except ShardError:
                local = None
            if not same_build(local, kind, config):
                shutil.rmtree(self.work)

    def _ledger(self) -> dict:
        """{files: {rel: sha256 moved into place}, sent: {temporary: sha256 checked}, stale: [files to remove],
        done: the last publish ended with its manifest, replace: id of the store's manifest --overwrite allowed}"""
        try:
            d = json.loads(self.ledger_path.read_text())
            out = {"files": dict(d["files"]), "sent": dict(d["sent"]), "stale": list(d["stale"]),
                   "done": bool(d["done"]), "replace": d.get("replace")}
        except (OSError, ValueError, KeyError, TypeError):
            return {"files": {}, "sent": {}, "stale": [], "done": True, "replace": None}
        bad = [f for f in [*out["files"], *out["sent"], *out["stale"]] if not inside(f)]
        if bad:  # a publish removes the ledger's stale files: none may lie outside the store's folder
            raise OutputError(f"{self.ledger_path}: names {bad[0]!r}, not a path inside {self.url}; delete the ledger "
                              "to publish afresh")
        return out

    def _record(self, ledger: dict) -> None:
        self.ledger_path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.ledger_path, {"url": self.url, **ledger})

    def publish(self) -> int:
        """Publish the complete local build (see the module doc); returns the files sent (0: all there already)."""
        m = read_manifest(self.work)
        if not m.complete:
            raise OutputError(f"{self.work}: the build is not complete; nothing published to {self.url}")
        expected = {s.path: s.sha256 for rec in m.splits.values() for s in rec.shards}
        files = sorted(p.relative_to(self.work).as_posix() for p in self.work.rglob("*")
                       if p.is_file() and not any(part.startswith(".") for part in p.relative_to(self.work).parts))
        files = [f for f in files if f != MANIFEST_NAME] + [MANIFEST_NAME]  # the manifest last
        sha = {f: expected.get(f) or sha256_file(self.work / f) for f in files}
        ledger = self._ledger()
        old = self.remote_manifest()
        if old is not None and not same_build(old, m.kind, m.config) and _manifest_id(old) != ledger["replace"]:
            raise OutputError(f"{self.url}: now holds another build (written since this build began); pass "
                              f"--overwrite to replace it")
        # what an earlier publish here put in place and this build lacks: to remove before the manifest lands
        ledger["stale"] = sorted(set(ledger["stale"]) | (set(ledger["files"]) - set(files)))
        if old is not None and old != m:  # another build there: what the ledger says is in place may be gone
            ledger["files"] = {}
        with self._errors("cannot list"):  # one listing: a file counts as in place only if it is there, whole
            there = {p[len(self.root) + 1:]: info.get("size") for p, info in
                     (self.fs.find(self.root, detail=True) if self.fs.isdir(self.root) else {}).items()}
        todo = [f for f in files if ledger["files"].get(f) != sha[f] or there.get(f) != (self.work / f).stat().st_size]
        if not todo:
            return 0
        if old is not None and old != m:  # its shards that this build lacks, kept in the ledger past the manifest
            ledger["stale"] = sorted(set(ledger["stale"]) | {s.path for r in old.splits.values() for s in r.shards})
        ledger["done"] = False
        self._record(ledger)  # from here a store without a manifest is our publish under way
        tmp = {f: _tmp_name(f, sha[f]) for f in todo}
        sent = 0
        for f in todo:  # 1: every file to its temporary name; the store's content untouched
            if ledger["sent"].get(tmp[f]) != sha[f] or there.get(tmp[f]) != (self.work / f).stat().st_size:
                self._upload(f, tmp[f], sha[f], expected.get(f) is not None)
                ledger["sent"][tmp[f]] = sha[f]
                self._record(ledger)
                sent += 1
        with self._errors("cannot publish"):  # 2: into place, the manifest last
            if old is not None and old != m:  # no manifest claims the files while they are replaced
                self.fs.rm_file(f"{self.root}/{MANIFEST_NAME}")
            for f in todo:
                if f == MANIFEST_NAME:  # the old build's extra files, and temporaries of an earlier try
                    for rel in sorted(set(ledger["stale"]) - set(files)) + sorted(set(ledger["sent"]) - set(tmp.values())):
                        if self._exists(rel):
                            self.fs.rm_file(f"{self.root}/{rel}")
                        ledger["sent"].pop(rel, None)
                        ledger["files"].pop(rel, None)
                self.fs.mv(f"{self.root}/{tmp[f]}", f"{self.root}/{f}")
                ledger["sent"].pop(tmp[f], None)
                ledger["files"][f] = sha[f]
                if f == MANIFEST_NAME:
                    ledger.update(stale=[], done=True, replace=None)
                self._record(ledger)
        return sent

    def _exists(self, rel: str) -> bool:
        with self._errors("cannot read"):
            return self.fs.exists(f"{self.root}/{rel}")

    def _upload(self, rel: str, tmp: str, sha: str, from_manifest: bool) -> None:
        src, dst = self.work / rel, f"{self.root}/{tmp}"
        h = hashlib.sha256()
        with self._errors(f"cannot write {rel}"):
            try:
                fout = self.fs.open(dst, "wb")
            except FileNotFoundError:  # a store with real folders (memory://, sftp://): object stores need none
                self.fs.makedirs(dst.rsplit("/", 1)[0], exist_ok=True)
                fout = self.fs.open(dst, "wb")
            with open(src, "rb") as fin, fout:
                while chunk := fin.read(BLOCK):
                    h.update(chunk)
                    fout.write(chunk)
        if h.hexdigest() != sha:
            with self._errors():
                self.fs.rm_file(dst)
            raise OutputError(f"{src}: sha256 differs from the {'manifest' if from_manifest else 'file read before'}'s; "
                              f"run `dpr-data verify {self.work}`; nothing at {self.url} was replaced")


def _manifest_id(m: Manifest) -> str:
    return hashlib.sha256(m.model_dump_json().encode()).hexdigest()


def _tmp_name(rel: str, sha: str) -> str:
    parent, _, name = rel.rpartition("/")
    return f"{parent + '/' if parent else ''}.{name}.{sha[:12]}.tmp"


def _hidden(p: str) -> bool:
    return p.rstrip("/").rsplit("/", 1)[-1].startswith(".")

