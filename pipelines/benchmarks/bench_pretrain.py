"""Benchmark of pretraining throughput: every method against instance in the same run (the cost of each branch).

    python pipelines/benchmarks/bench_pretrain.py [--steps 12] [--batch-size 32] [--resolution 112] [--device auto]
                                       [--augment loader|device|device-decode] [--workers 2] [--frames 200]
                                       [--methods instance moco pixcontrast pixpro pri3d dpr] [--streams-only]

Source: build-scannet shards of a make-sample source. Each method trains --steps steps at a fixed
resolution (the first two are warm-up and not counted); samples/s is the median over the rest. Then the two
streams alone, in this process (one core, no workers): the frame-pair stream (pri3d's: two frames decoded, their
correspondences, two views) against the single-frame two-view stream, a batch of each in turns, samples/s the
median over --stream-batches rounds.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import statistics
from pathlib import Path

from dpr_data.tables import print_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--resolution", type=int, default=112)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--augment", default="loader", choices=("loader", "device", "device-decode"),
                    help="where the views are made (device-decode: nvjpeg and the augmentations on the GPU)")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    ap.add_argument("--frames", type=int, default=200, help="frames in the sample source")
    ap.add_argument("--work", type=Path, default=Path("bench_out/pretrain"))
    ap.add_argument("--methods", nargs="+", default=["instance", "moco", "pixcontrast", "pixpro", "pri3d", "dpr"],
                    help="the first is the baseline of the ratios")
    ap.add_argument("--stream-batches", type=int, default=12)
    ap.add_argument("--streams-only", action="store_true", help="only the loader comparison")
    a = ap.parse_args()
    import torch

    from dpr_data.loaders import DataError
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig
    from dpr_data.scannet.sample import make_sample
    from dpr_models.pretrain.config import PretrainConfig
    from dpr_models.pretrain.train import train

    shards = a.work / f"shards-{a.frames}"
    if not (shards / "manifest.json").exists():
        source = a.work / f"source-{a.frames}"
        shutil.rmtree(source, ignore_errors=True)
        make_sample(source, frames=a.frames, scenes={"scene0000_00": "train"}, unique_frames=20)
        build_scannet(BuildScanNetConfig(source=source, out=shards, frame_skip=1, max_invalid_depth=1.0,
                                         progress=False))
    rows = []
    for method in ([] if a.streams_only else a.methods):
        run = a.work / f"run-{method}"
        shutil.rmtree(run, ignore_errors=True)
        try:
            train(PretrainConfig(data=shards, out=run, method=method, batch_size=a.batch_size, epochs=100,
                                 low_resolution=a.resolution, high_resolution=a.resolution, num_workers=a.workers,
                                 augment=a.augment if method != "pri3d" else "loader",  # pairs: made in the loader
                                 max_steps=a.steps, checkpoint_every=10**9, device=a.device, progress=False))
        except (ValueError, DataError) as e:  # e.g. pri3d: too few frame pairs for this batch; the others go on
            print(f"{method}: not measured: {e}", flush=True)
            continue
        with open(run / "metrics.csv") as f:
            sps = [float(r["samples_per_s"]) for r in csv.DictReader(f)][2:]
        rows.append((method, statistics.median(sps)))
    device = a.device if a.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    if rows:
        print_methods(a, rows, device, torch.get_num_threads())
    streams(a, shards)


def streams(a, shards: Path) -> None:
    """The two streams batch by batch in turns (one of each per round, so a load on the machine falls on both),
    samples/s the median over --stream-batches rounds after a warm-up batch of each."""
    import time

    from dpr_data.loaders import pair_loader, pretrain_loader

    kw = dict(batch_size=a.batch_size, resolution=a.resolution, seed=0, num_workers=0, normalize=False)
    # no shuffle buffer (the pair stream has none): its filling would put a whole buffer's decoding into one batch
    loaders = {"single-frame": pretrain_loader(shards, "train", shuffle_buffer=1, **kw),
               "frame-pair": pair_loader(shards, "train", **kw)}
    its = {name: iter(loader) for name, loader in loaders.items()}
    rates: dict[str, list[float]] = {name: [] for name in loaders}

    def batch(name: str) -> int:
        try:
            return len(next(its[name])["view1"])
        except StopIteration:  # the next epoch
            its[name] = iter(loaders[name])
            return len(next(its[name])["view1"])

    for name in loaders:
        batch(name)  # warm-up
    for _ in range(a.stream_batches):
        for name in loaders:
            t = time.perf_counter()
            n = batch(name)
            rates[name].append(n / (time.perf_counter() - t))
    med = {name: statistics.median(r) for name, r in rates.items()}
    print(f"\nstreams at {a.resolution} px, batch {a.batch_size}, one core (no workers), median of "
          f"{a.stream_batches} rounds")
    print_table(["stream", "samples/s", "vs single-frame"],
                [[name, f"{r:.1f}", f"{r / med['single-frame']:.2f}x"] for name, r in med.items()])


def print_methods(a, rows: list, device: str, threads: int) -> None:
    print(f"pretraining at {a.resolution} px, batch {a.batch_size}, on {device} ({threads} threads), "
          f"augment={a.augment}, {a.workers} workers")
    print_table(["method", "samples/s", f"vs {rows[0][0]}"], [[m, f"{s:.1f}", f"{s / rows[0][1]:.2f}x"] for m, s in rows])


if __name__ == "__main__":
    main()
