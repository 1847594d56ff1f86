"""build-scannet: select frames, hand chunks to worker processes, pack their records into shards in order.

Flow, and why it is deterministic, resumable and flat in memory:
1. Plan (main process): each scan's frame headers are walked (no payload read); frames 0, k, 2k, ... are
   selected; frames with a non-finite pose are dropped; the rest are cut into chunks of CHUNK_FRAMES.
2. Work (N processes): each chunk is decoded, checked, aligned and encoded into its own staging tar
   OUT/.staging/<scene>/<chunk>.tar (+ .json with its stats), written atomically. A worker holds one frame.
3. Pack (main process): scenes are taken in scene-id order, each once all its chunks are staged and ok,
   and their samples are appended to the split's rolling shards. Shard contents therefore depend only on
   the input and the options, never on --workers or on timing. A scene with any error contributes nothing.
A killed build leaves finished staging chunks behind; a rerun with the same options re-stages only what is
missing and packs again, producing the same bytes. Staging is removed once a build ends with no error.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import zipfile
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from tqdm import tqdm

from .. import faults
from ..engines import UnitLost, engine_session, run_units, task_pool
from ..errors import DprDataError, OutputError, ShardError, SourceError
from ..shards.index import read_index, write_index
from ..shards.manifest import INDEX_NAME, MANIFEST_NAME, Manifest, SceneRecord, ShardRecord, write_manifest
from ..shards.output_dir import begin_output, commit_output, remove_unlisted_shards
from ..shards.pack import SplitPacker
from ..shards.verify import sha256_file
from ..storage import as_path, identity, is_url, storage_errors
from .config import BuildScanNetConfig
from .frames import INDEX_SCHEMA, ChunkResult, ChunkTask, EncodeOptions, load_staged, process_chunk
from .sens import FrameEntry
from .source import SceneSource, find_scenes, open_scan
from .splits import SPLITS, keep_fraction, split_of

log = logging.getLogger(__name__)

KIND = "scannet"
CHUNK_FRAMES = 16
STAGING = ".staging"
SUPPORTED_DEPTH = {"raw_ushort", "zlib_ushort", "png_ushort"}
SUPPORTED_COLOR = {"raw", "png", "jpeg"}


class BuildFailed(DprDataError):
    """--on-error fail: the build stopped at the first bad scene."""


def shard_pattern(split: str) -> str:
    return f"scannet-{split}-%06d.tar"


@dataclass
class ScenePlan:
    source: SceneSource
    record: SceneRecord
    tasks: list[ChunkTask] = field(default_factory=list)


@dataclass
class BuildReport:
    out: Path
    manifest: Manifest
    errors: list[str]
    up_to_date: bool = False

    @property
    def ok(self) -> bool:
        return not self.errors


# --- the output folder ------------------------------------------------------------------------------

def _clear_output(out: Path) -> None:
    """Remove what a build writes, and nothing else of the folder."""
    for name in (MANIFEST_NAME, INDEX_NAME):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / STAGING, ignore_errors=True)
    for split in SPLITS:
        for p in (out / split).glob("scannet-*.tar"):
            p.unlink()


def prepare_output(out: Path, cfg: BuildScanNetConfig) -> tuple[Manifest | None, Path]:
    """Check OUT may be written; returns the manifest of an earlier build with the same options (to resume) and the
    folder to build in (OUT, or beside it while an --overwrite replaces another build)."""
    return begin_output(out, KIND, cfg.output_config(), cfg.overwrite, _clear_output)


def _nothing_written(scenes: list, manifest: Manifest, cfg: BuildScanNetConfig) -> str:
    """Why a build holds no frame, as counts: scenes left out and why, frames dropped and why."""
    recs = manifest.scenes.values()
    dropped: dict[str, int] = {}
    for r in recs:
        for k, n in r.dropped.items():
            dropped[k] = dropped.get(k, 0) + n
    parts = [f"{len(scenes)} scene(s) found", f"{len(manifest.skipped)} in no split list",
             f"{len(scenes) - len(manifest.skipped) - len(manifest.scenes)} left out by --fraction {cfg.fraction}",
             f"{sum(r.status == 'error' for r in recs)} failed", f"{sum(r.frames_read for r in recs)} frame(s) read"]
    parts += [f"{n} dropped for {k}" for k, n in sorted(dropped.items())]
    return ", ".join(parts)


def _split_intact(out: Path, old: Manifest, split: str) -> bool:
    rec = old.splits.get(split)
    if rec is None:
        return False
    if any(s.status != "ok" for s in old.scenes.values() if s.split == split):
        return False  # retry scenes that failed last time
    for shard in rec.shards:
        p = out / shard.path
        if not p.is_file() or p.stat().st_size != shard.num_bytes or sha256_file(p) != shard.sha256:
            log.info("%s: changed since the last build; rebuilding split %s", p, split)
            return False
    return True


# --- planning ---------------------------------------------------------------------------------------

def _plan_scene(src: SceneSource, split: str, cfg: BuildScanNetConfig, out: Path, opts: EncodeOptions) -> ScenePlan:
    plan = ScenePlan(src, SceneRecord(split=split))
    try:
        with open_scan(src) as reader:
            h = reader.header
            if h.depth_compression not in SUPPORTED_DEPTH:
                raise SourceError(f"{src.path}: depth compression '{h.depth_compression}' is not supported "
                                  f"(supported: {', '.join(sorted(SUPPORTED_DEPTH - {'png_ushort'}))})")
            if h.color_compression not in SUPPORTED_COLOR:
                raise SourceError(f"{src.path}: colour compression '{h.color_compression}' is not supported")
            if is_url(src.path) and src.kind == "sens":  # a walk of a store is minutes: kept for a rerun
                entries = _cached_index(reader, out / STAGING / src.scene_id / "frames.npz")[::cfg.frame_skip]
            else:
                entries = reader.index(cfg.frame_skip)
    except SourceError as e:
        plan.record.status, plan.record.error = "error", str(e)
        return plan
    plan.record.frames_read = len(entries)
    good = [e for e in entries if np.isfinite(e.camera_to_world).all()]
    if len(good) < len(entries):
        plan.record.dropped["invalid_pose"] = len(entries) - len(good)
    for i, start in enumerate(range(0, len(good), CHUNK_FRAMES)):
        plan.tasks.append(ChunkTask(src, split, i, tuple(good[start:start + CHUNK_FRAMES]),
                                    out / STAGING / src.scene_id / f"{i:05d}.tar", opts))
    return plan


def _cached_index(reader, path: Path) -> list[FrameEntry]:
    """Every frame header of a scan on a store, walked once per build: saved beside the build's staged chunks
    (removed with them when the build completes), reloaded by a rerun while the object is the same (size, ETag)."""
    with storage_errors(str(reader.path), SourceError, "cannot read"):
        ident = np.frombuffer(json.dumps(identity(reader.path), default=str).encode(), np.uint8)
    try:
        with np.load(path, allow_pickle=False) as z:
            if z["identity"].tobytes() == ident.tobytes():
                poses, ints = z["poses"], z["ints"]
                return [FrameEntry(int(i[0]), poses[k], None if i[1] < 0 else int(i[1]), None if i[2] < 0 else int(i[2]),
                                   int(i[3]), int(i[4]), int(i[5])) for k, i in enumerate(ints)]
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        pass
    entries = reader.index(1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, identity=ident, poses=np.stack([e.camera_to_world for e in entries]).astype(np.float32)
                 if entries else np.zeros((0, 4, 4), np.float32),
                 ints=np.array([[e.index, -1 if e.timestamp_color is None else e.timestamp_color,
                                 -1 if e.timestamp_depth is None else e.timestamp_depth, e.color_offset, e.color_size,
                                 e.depth_size] for e in entries], np.int64).reshape(-1, 6))
    os.replace(tmp, path)
    return entries


PLAN_THREADS = 32  # scans planned at once from a store: each header walk is one range request per frame


def _plan_scenes(todo: list[tuple[SceneSource, str]], cfg: BuildScanNetConfig, out: Path,
                 opts: EncodeOptions) -> list[ScenePlan]:
    """Every scene's plan, in order. From a store, the header walks (latency-bound) run in threads, PLAN_THREADS
    scans at once, with a progress bar; locally, one after another (each is a few milliseconds)."""
    if not is_url(cfg.source) or len(todo) <= 1:
        return [_plan_scene(src, split, cfg, out, opts) for src, split in todo]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(PLAN_THREADS, len(todo))) as pool:
        return list(tqdm(pool.map(lambda t: _plan_scene(t[0], t[1], cfg, out, opts), todo), total=len(todo),
                         unit="scan", desc="build-scannet: frame headers", disable=not cfg.progress))


def _run_tasks(tasks: list[ChunkTask], workers: int, engine: str = "local",
               address: str | None = None) -> Iterator[ChunkResult]:
    """Results as they finish: in this process (local engine, one worker), worker processes or Ray tasks. A chunk
    the engine lost (its worker died on every retry) comes back as that chunk's error, so its scene is reported
    by name like a bad one."""
    if not tasks:
        return
    if engine == "local" and (workers <= 1 or len(tasks) <= 1):
        yield from map(process_chunk, tasks)
        return
    # forked by the forkserver, not from this process (it has threads: tqdm, OpenCV); a Ctrl-C ends the workers
    # quietly (engines/local.py)
    # an interrupt or error ends the workers at once (task_pool), dropping what is queued
    with task_pool(engine, min(workers, len(tasks)), address=address) as pool:
        for t, f in run_units(pool, process_chunk, tasks, lambda t: (t,), 4 * pool.capacity):
            try:
                yield f.result()
            except UnitLost as e:
                yield ChunkResult(t.scene.scene_id, t.chunk, len(t.entries), status="error",
                                  error=f"{t.scene.path} chunk {t.chunk}: {e}")


# --- packing ----------------------------------------------------------------------------------------

class _SplitPacker:
    def __init__(self, out: Path, split: str, cfg: BuildScanNetConfig):
        self.packer = SplitPacker(out, split, shard_pattern(split), cfg.shard_max_samples, cfg.shard_max_bytes)
        self.tables: list[pa.Table] = []

    def pack(self, plan: ScenePlan, results: list[ChunkResult]) -> None:
        rec = plan.record
        dropped = Counter(rec.dropped)
        for task, r in zip(plan.tasks, results):
            placed = self.packer.add_staged(task.staging_tar)
            for (key, shard), row in zip(placed, r.rows, strict=True):
                if key != row["key"]:
                    raise ShardError(f"{task.staging_tar}: holds {key}, its record says {row['key']}")
                row["shard"] = shard
            self.tables.append(pa.Table.from_pylist(r.rows, schema=INDEX_SCHEMA))
            rec.frames_written += r.frames_written
            dropped.update(r.dropped)
        rec.dropped = dict(sorted(dropped.items()))
        rec.status = "ok"

    def close(self) -> list[ShardRecord]:
        return self.packer.close()


def _remove_stale_shards(out: Path, manifest: Manifest) -> None:
    """Shards left by an earlier build of the same options that this build no longer writes, and temporaries of
    writers a kill stopped before their rename."""
    remove_unlisted_shards(out, manifest)


# --- the build --------------------------------------------------------------------------------------

def build_scannet(cfg: BuildScanNetConfig) -> BuildReport:
    """Build (or resume) OUT from SOURCE. Raises DprDataError for a problem with the whole build; a bad
    scene is recorded in the manifest and listed in the report's errors (or raises, with --on-error fail)."""
    with engine_session(cfg.engine, cfg.workers, cfg.ray_address):  # ready (Ray connected) before OUT is touched
        return _build(cfg)


def _build(cfg: BuildScanNetConfig) -> BuildReport:
    final = as_path(cfg.out, OutputError)  # a folder, or a URL published to when complete
    scenes = find_scenes(cfg.source)
    old, out = prepare_output(final, cfg)  # out: where this run writes (final, or its --overwrite staging)
    opts = EncodeOptions(cfg.out_size, cfg.jpeg_quality, cfg.max_invalid_depth, cfg.depth_codec)
    manifest = Manifest(kind=KIND, config=cfg.output_config())

    wanted: dict[str, list[SceneSource]] = {s: [] for s in SPLITS}
    for src in scenes:
        split = split_of(src.scene_id, cfg.split)
        if split is None:
            manifest.skipped[src.scene_id] = "in none of ScanNet's split lists (use --split to assign one)"
            log.warning("skipped %s: in none of ScanNet's split lists (use --split to assign one)", src.path)
        elif keep_fraction(src.scene_id, cfg.fraction, cfg.fraction_seed):
            wanted[split].append(src)

    kept: set[str] = set()
    if old is not None and old.complete:
        for split, srcs in wanted.items():
            old_ids = sorted(k for k, v in old.scenes.items() if v.split == split)
            if old_ids == [s.scene_id for s in srcs] and _split_intact(out, old, split):
                kept.add(split)
                manifest.splits[split] = old.splits[split]
                manifest.scenes.update({k: old.scenes[k] for k in old_ids})

    plans: dict[str, deque[ScenePlan]] = {split: deque() for split in SPLITS if split not in kept}
    for p in _plan_scenes([(s, split) for split in plans for s in wanted[split]], cfg, out, opts):
        plans[p.record.split].append(p)
        manifest.scenes[p.source.scene_id] = p.record
    errors: list[str] = []
    if all(s in kept for s in SPLITS):
        commit_output(out, final, _clear_output)  # nothing locally; a URL's publish finished if it was cut short
        return BuildReport(final, old, errors, up_to_date=True)
    write_manifest(out, manifest)  # records the options now, so a killed build is resumed, not refused

    tasks = [t for q in plans.values() for p in q for t in p.tasks]
    results: dict[tuple[str, int], ChunkResult] = {}
    pending = []
    for t in tasks:
        r = load_staged(t)
        if r is None:
            pending.append(t)
        else:
            results[(t.scene.scene_id, t.chunk)] = r
    packers = {split: _SplitPacker(out, split, cfg) for split in plans}

    def fail_or_record(plan: ScenePlan, msg: str) -> None:
        plan.record.status, plan.record.error = "error", msg
        errors.append(msg)
        if cfg.on_error == "fail":
            for p in packers.values():
                p.packer.abort()
            write_manifest(out, manifest)
            raise BuildFailed(msg)

    def advance() -> None:
        for split, queue in plans.items():
            while queue:
                plan = queue[0]
                if plan.record.status == "error":
                    fail_or_record(queue.popleft(), plan.record.error)
                    continue
                keys = [(plan.source.scene_id, t.chunk) for t in plan.tasks]
                if not all(k in results for k in keys):
                    break
                queue.popleft()
                chunk_results = [results.pop(k) for k in keys]
                bad = next((r for r in chunk_results if r.status != "ok"), None)
                if bad is not None:
                    fail_or_record(plan, bad.error)
                else:
                    packers[split].pack(plan, chunk_results)

    total = sum(len(t.entries) for t in tasks)
    staged = total - sum(len(t.entries) for t in pending)
    with tqdm(total=total, initial=staged, unit="frame", desc="build-scannet", disable=not cfg.progress,
              dynamic_ncols=True) as bar:
        advance()
        workers = cfg.num_workers if cfg.engine == "local" else cfg.workers  # ray, 0: the cluster's CPUs
        for r in _run_tasks(pending, workers, cfg.engine, cfg.ray_address):
            results[(r.scene_id, r.chunk)] = r
            bar.update(r.num_frames)
            advance()
            faults.point("unit")
        advance()

    old_index = read_index(out) if kept else None
    tables = [INDEX_SCHEMA.empty_table()]
    for split in SPLITS:
        if split in packers:
            manifest.set_split(split, packers[split].close())
            tables.extend(packers[split].tables)
        elif split in kept:
            tables.append(old_index.filter(pc.equal(old_index["split"], split)).cast(INDEX_SCHEMA))
    if not any(r.num_samples for r in manifest.splits.values()):
        write_manifest(out, manifest)  # left incomplete, with each scene's record: a rerun resumes
        first = f"; the first failure: {errors[0]}" if errors else ""
        raise BuildFailed(f"{final}: the build wrote no frames ({_nothing_written(scenes, manifest, cfg)}){first}")
    _remove_stale_shards(out, manifest)
    write_index(out, pa.concat_tables(tables))
    manifest.complete = True
    write_manifest(out, manifest)
    if not errors:
        shutil.rmtree(out / STAGING, ignore_errors=True)
    commit_output(out, final, _clear_output)
    return BuildReport(final, manifest, errors)

