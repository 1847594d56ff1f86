"""Benchmark of `dpr-data build-scannet` against ScanNet's official approach and the codec floor.

    python pipelines/benchmarks/bench_build_scannet.py [--scenes 2] [--frames 1500] [--frame-skip 10] [--approaches NAME ...]
    python pipelines/benchmarks/bench_build_scannet.py --ray-scheduling 2000     # units/s the Ray engine's driver schedules

Source: procedural ScanNet-layout scans (1296x968 JPEG colour, 640x480 zlib depth; 30 rendered frames per
scan, repeated, so making it is quick while every frame costs the same to decode). Every approach runs in
its own subprocess, one after the other, in this one run; peak RSS is sampled over the whole process tree.

- dpr (1 worker), dpr (all cores): build_scannet, frames/s per core and in all.
- dpr --engine ray (all cores): the same on a local Ray of every core, once with Ray started inside the timed
  run, once with Ray already up (a cluster's case). Same bytes; the cost is Ray's start and per-task overhead.
- official: a faithful Python 3 port of ScanNet's SensorData.py (pipelines/reference/) loads each scan,
  exports every k-th frame to JPEG/PNG/txt files at the output size, and webdataset's ShardWriter packs
  them. "official, f.read" is the same with the original's byte-by-byte payload reads replaced.
- codec floor: only decoding each selected colour (full-size JPEG decode) and depth frame and encoding the
  outputs; "codec floor, reduced decode" decodes the JPEG at 1/4 size in the DCT domain, as dpr does.
A last pair of rows repeats dpr and the official approach on one scan twice as long: RSS per scan size.
Ratios are printed against numbers measured in this same run; nothing here is a pass/fail test.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import psutil

from dpr_data.tables import print_table

# --- the approaches (each runs in a child process: `--run NAME`) -------------------------------------

def run_dpr(src: Path, out: Path, skip: int, workers: int) -> int:
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    r = build_scannet(BuildScanNetConfig(source=src, out=out, frame_skip=skip, workers=workers, progress=False))
    return sum(s.frames_read for s in r.manifest.scenes.values())


def run_dpr_ray(src: Path, out: Path, skip: int, warm: bool):
    """build_scannet --engine ray on a local Ray of every core; warm: Ray started before the clock (returned as
    setup time, taken off), as on a cluster that is already up."""
    import logging

    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    setup = 0.0
    if warm:
        import ray

        t = time.perf_counter()
        ray.init(num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING)
        setup = time.perf_counter() - t
    r = build_scannet(BuildScanNetConfig(source=src, out=out, frame_skip=skip, workers=0, engine="ray",
                                         progress=False))
    return sum(s.frames_read for s in r.manifest.scenes.values()), setup


def ray_scheduling(tasks: int) -> dict:
    """What the driver can schedule: `tasks` no-op units through the Ray engine's pool (as build-scannet submits
    chunks: 4 per CPU in flight) on a local Ray of every core, and what that costs a whole-ScanNet plan."""
    import logging
    from concurrent.futures import FIRST_COMPLETED, wait

    import ray

    from dpr_data.engines import task_pool

    ray.init(num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    try:
        with task_pool("ray", 0) as pool:
            pool.submit(abs, 1).result()  # workers up
            t, running, todo = time.perf_counter(), set(), iter(range(tasks))
            while True:
                while len(running) < 4 * pool.capacity and (i := next(todo, None)) is not None:
                    running.add(pool.submit(abs, i))
                if not running:
                    break
                _, running = wait(running, return_when=FIRST_COMPLETED)
            rate = tasks / (time.perf_counter() - t)
    finally:
        ray.shutdown()
    chunks = 1513 * -(-2500 // 10 // 16)  # 1513 scans of ~2500 frames, every 10th, 16 frames a chunk
    return {"tasks": tasks, "tasks_per_s": rate, "scannet_chunks": chunks, "scannet_overhead_s": chunks / rate}


def run_official(src: Path, out: Path, skip: int, fast_read: bool) -> int:
    import webdataset as wds
    from reference.scannet_sensordata import export_scan

    n = 0
    (out / "shards").mkdir(parents=True, exist_ok=True)
    with wds.ShardWriter(str(out / "shards" / "scannet-%06d.tar"), maxcount=2000, verbose=0) as sink:
        for scene_dir in sorted((src / "scans").iterdir()):
            sid = scene_dir.name
            export = out / "export" / sid
            with contextlib.redirect_stdout(io.StringIO()):
                sd = export_scan(str(scene_dir / f"{sid}.sens"), str(export), frame_skip=skip,
                                 image_size=[240, 320], fast_read=fast_read)
            for f in range(0, len(sd.frames), skip):
                sink.write({
                    "__key__": f"{sid}/{f:06d}",
                    "jpg": (export / "color" / f"{f}.jpg").read_bytes(),
                    "depth.png": (export / "depth" / f"{f}.png").read_bytes(),
                    "pose.txt": (export / "pose" / f"{f}.txt").read_bytes(),
                })
                n += 1
            del sd
    return n


def run_floor(src: Path, out: Path, skip: int, reduce: int) -> int:
    import cv2
    import numpy as np

    from dpr_data.scannet.sens import SensReader, decode_color, decode_depth

    cv2.setNumThreads(1)
    n = 0
    rgb_out = depth_out = None
    for scene_dir in sorted((src / "scans").iterdir()):
        with SensReader(scene_dir / f"{scene_dir.name}.sens") as r:
            h = r.header
            for e in r.index(skip):
                raw = r.read(e)
                color = decode_color(raw.color_bytes, h.color_compression, h.color_width, h.color_height, reduce)
                depth = decode_depth(raw.depth_bytes, h.depth_compression, h.depth_width, h.depth_height)
                if rgb_out is None:  # output-sized images to encode (made once: encoding is what is timed)
                    rgb_out = cv2.resize(color, (320, 240))
                    depth_out = np.ascontiguousarray(depth[::2, ::2])
                cv2.imencode(".jpg", rgb_out, [cv2.IMWRITE_JPEG_QUALITY, 90])
                cv2.imencode(".png", depth_out, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                n += 1
    return n


APPROACHES = {
    "dpr (1 worker)": lambda a: run_dpr(a.src, a.out, a.frame_skip, 1),
    "dpr (all cores)": lambda a: run_dpr(a.src, a.out, a.frame_skip, 0),
    "dpr --engine ray (all cores), Ray started in the run": lambda a: run_dpr_ray(a.src, a.out, a.frame_skip, False),
    "dpr --engine ray (all cores), Ray already up": lambda a: run_dpr_ray(a.src, a.out, a.frame_skip, True),
    "official SensorData.py + ShardWriter": lambda a: run_official(a.src, a.out, a.frame_skip, False),
    "official, f.read": lambda a: run_official(a.src, a.out, a.frame_skip, True),
    "codec floor": lambda a: run_floor(a.src, a.out, a.frame_skip, 1),
    "codec floor, reduced decode": lambda a: run_floor(a.src, a.out, a.frame_skip, 4),
}
CORES = {k: len(os.sched_getaffinity(0)) for k in APPROACHES if "all cores" in k}


# --- measuring ---------------------------------------------------------------------------------------

def measure(name: str, src: Path, out: Path, skip: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, __file__, "--run", name, "--src", str(src), "--out", str(out), "--frame-skip", str(skip)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    ps = psutil.Process(proc.pid)
    peak = 0
    while proc.poll() is None:
        try:
            rss = sum(p.memory_info().rss for p in [ps, *ps.children(recursive=True)])
            peak = max(peak, rss)
        except psutil.Error:
            pass
        time.sleep(0.05)
    if proc.returncode != 0:
        raise SystemExit(f"{name} failed (exit {proc.returncode})")
    result = json.loads(proc.stdout.read().strip().splitlines()[-1])
    frames, seconds = result["frames"], result["seconds"]
    shutil.rmtree(out, ignore_errors=True)
    cores = CORES.get(name, 1)
    return {"approach": name, "frames": frames, "seconds": seconds, "fps": frames / seconds,
            "fps_per_core": frames / seconds / cores, "cores": cores, "peak_rss_mb": peak / 2**20}


def make_source(root: Path, scenes: int, frames: int) -> Path:
    from dpr_data.scannet.sample import make_sample

    src = root / f"source-{scenes}x{frames}"
    done = src / ".complete"
    if not done.exists():
        shutil.rmtree(src, ignore_errors=True)
        ids = ["scene0000_00", "scene0001_00", "scene0002_00", "scene0011_00"][:scenes]
        make_sample(src, frames=frames, scenes=dict.fromkeys(ids, "train"), unique_frames=30)
        done.touch()
    return src


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=1500, help="frames per scan")
    ap.add_argument("--frame-skip", type=int, default=10)
    ap.add_argument("--work", type=Path, default=Path("bench_out"))
    ap.add_argument("--approaches", nargs="+", help="only these rows (names as printed; default: all)")
    ap.add_argument("--ray-scheduling", type=int, default=0, metavar="N",
                    help="only measure the Ray engine's scheduling rate over N no-op units")
    ap.add_argument("--run", help=argparse.SUPPRESS)
    ap.add_argument("--src", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.run:  # child: time the work itself, not the interpreter's start
        t0 = time.perf_counter()
        frames = APPROACHES[a.run](a)
        seconds = time.perf_counter() - t0
        if isinstance(frames, tuple):  # (frames, set-up seconds not to count)
            frames, setup = frames
            seconds -= setup
        print(json.dumps({"frames": frames, "seconds": seconds}))
        return
    if a.ray_scheduling:
        r = ray_scheduling(a.ray_scheduling)
        print(f"Ray engine scheduling on {len(os.sched_getaffinity(0))} local CPUs: {r['tasks_per_s']:.0f} units/s over "
              f"{r['tasks']} no-op units; a whole-ScanNet plan ({r['scannet_chunks']} chunks) spends "
              f"{r['scannet_overhead_s']:.0f} s of driver time scheduling")
        return

    a.work.mkdir(parents=True, exist_ok=True)
    src = make_source(a.work, a.scenes, a.frames)
    size = sum(p.stat().st_size for p in src.rglob("*.sens"))
    print(f"source: {a.scenes} scans x {a.frames} frames ({size / 2**30:.2f} GiB of .sens), frame-skip "
          f"{a.frame_skip}, output 320x240; {len(os.sched_getaffinity(0))} cores")
    rows = [measure(name, src, a.work / "out", a.frame_skip) for name in a.approaches or APPROACHES]
    long_src = make_source(a.work, 1, 2 * a.frames)
    for name in ("dpr (1 worker)", "official, f.read") if not a.approaches else ():
        r = measure(name, long_src, a.work / "out", a.frame_skip)
        r["approach"] += f", one {2 * a.frames}-frame scan"
        rows.append(r)

    ours = rows[0]["fps_per_core"]
    print()
    print_table(["approach", "frames", "s", "frames/s", "per core", "dpr/this", "peak RSS"],
                [[r["approach"], f"{r['frames']}", f"{r['seconds']:.1f}", f"{r['fps']:.1f}", f"{r['fps_per_core']:.1f}",
                  f"{ours / r['fps_per_core']:.2f}x", f"{r['peak_rss_mb']:.0f} MB"] for r in rows])
    (a.work / "bench_build_scannet.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
