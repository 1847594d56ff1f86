"""`dpr-data bench-loader`: where a loader spends its time, so a slow input pipeline is diagnosed at once.

Two measurements on the same split:
1. The real loader (N workers): samples/s, time to first batch, peak RSS of the process tree.
2. One process, stage by stage over the same samples, the share of each: for the pretrain stream reading
   (tar), JPEG decode, depth decode, the json, crop/resize/flip, depth pooling (summed-area tables and cells),
   colour jitter/blur/normalising, collating (to tensors); for BC reading, decoding, the rest of the
   transform and collating.
"""

from __future__ import annotations

import logging
import os
import tarfile
import threading
import time

import numpy as np
import psutil

from ..shards.decode import DecodeError, decode_member
from .bench_config import BenchLoader  # noqa: F401  (the options, light for the CLI)

log = logging.getLogger(__name__)


class _PeakRSS:
    def __init__(self):
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        me = psutil.Process()
        while not self._stop.is_set():
            try:
                self.peak = max(self.peak, sum(p.memory_info().rss for p in [me, *me.children(recursive=True)]))
            except psutil.Error:
                pass
            time.sleep(0.05)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def _loader(cfg: BenchLoader, workers: int):
    if cfg.kind == "pretrain":
        from .pretrain import pretrain_loader

        return pretrain_loader(cfg.path, cfg.split, batch_size=cfg.batch_size, resolution=cfg.resolution,
                               num_workers=workers)
    from .bc import bc_loader

    return bc_loader(cfg.path, cfg.split, batch_size=cfg.batch_size, num_workers=workers)


def measure_loader(cfg: BenchLoader) -> dict:
    loader = _loader(cfg, cfg.workers)
    n = min(cfg.batches, len(loader))
    with _PeakRSS() as rss:
        t0 = time.perf_counter()
        it = iter(loader)
        next(it)
        first = time.perf_counter() - t0
        t1 = time.perf_counter()
        for _ in range(n - 1):
            next(it)
        steady = time.perf_counter() - t1
    return {"samples_per_s": (n - 1) * cfg.batch_size / steady if n > 1 else float("nan"),
            "end_to_end_samples_per_s": n * cfg.batch_size / (first + steady),
            "first_batch_s": first, "peak_rss_mb": rss.peak / 2**20, "batches": n}


PRETRAIN_STAGES = ("read", "jpeg decode", "depth decode", "json", "crop, resize, flip", "depth pooling",
                   "colour jitter, blur, normalise", "collate")
BC_STAGES = ("read", "decode", "augment", "collate")


def measure_stages(cfg: BenchLoader) -> dict[str, float]:
    """Seconds per stage for batch_size * min(batches, 5) samples, in this process: for the pretrain stream
    each step of its transform (PRETRAIN_STAGES, timed inside it by a pretrain.Stages), for BC reading,
    decoding, the rest of the transform and collating (BC_STAGES)."""
    from .plan import ShardSpan
    from .pretrain import PretrainTransform, Stages
    from .stream import iter_span

    loader = _loader(cfg, 0)
    transform, collate = loader.transform, loader.collate
    stages = None
    if isinstance(transform, PretrainTransform):
        stages = Stages()
        transform = PretrainTransform(transform.resolution, transform.scale, transform.augment, transform.normalize,
                                      stages, color=transform.color)
    rng = np.random.default_rng(0)
    want = cfg.batch_size * min(cfg.batches, 5)
    times = {k: 0.0 for k in (PRETRAIN_STAGES if stages is not None else BC_STAGES)}
    batch, count = [], 0
    for path, num in loader.shards:
        t = time.perf_counter()
        try:
            for key, members in iter_span(loader.root, ShardSpan(path, 0, num)):
                times["read"] += time.perf_counter() - t
                if stages is None:
                    t = time.perf_counter()
                    for ext, data in members.items():
                        decode_member(ext, data)
                    times["decode"] += time.perf_counter() - t
                    t = time.perf_counter()
                    batch.append(transform(key, members, rng))  # decodes again, then augments
                    times["augment"] += time.perf_counter() - t
                else:
                    batch.append(transform(key, members, rng))  # its stages timed inside
                count += 1
                if len(batch) == cfg.batch_size:
                    t = time.perf_counter()
                    collate(batch)
                    times["collate"] += time.perf_counter() - t
                    batch = []
                if count >= want:
                    break
                t = time.perf_counter()
        except (tarfile.TarError, EOFError, OSError, DecodeError, ValueError) as e:
            log.warning("stage split: skipped the rest of %s: %s", loader.root / path, e)
        if count >= want:
            break
    if stages is None:
        times["augment"] = max(0.0, times["augment"] - times["decode"])  # the transform's own decode is not augmenting
    else:
        times.update({k: v for k, v in stages.seconds.items() if k in times})
    times["samples"] = count
    return times


def report(cfg: BenchLoader) -> str:
    real = measure_loader(cfg)
    st = measure_stages(cfg)
    names = [k for k in st if k != "samples"]
    total = sum(st[k] for k in names) or 1.0
    lines = [
        f"{cfg.path} ({cfg.kind}, split {cfg.split}, batch {cfg.batch_size}, {cfg.workers} workers, "
        f"{len(os.sched_getaffinity(0))} cores)",
        f"samples/s {real['samples_per_s']:.1f} after the first batch, {real['end_to_end_samples_per_s']:.1f} "
        f"end to end, over {real['batches']} batches; first batch after "
        f"{real['first_batch_s']:.2f} s; peak RSS {real['peak_rss_mb']:.0f} MB",
        f"one process, per sample ({st['samples']} samples):",
    ]
    for k in names:
        lines.append(f"  {k:<32}{1000 * st[k] / st['samples']:8.3f} ms  {100 * st[k] / total:5.1f}%")
    lines.append(f"  single-process ceiling {st['samples'] / total:.1f} samples/s per core")
    return "\n".join(lines)
