"""Worker start-up: the project's forkserver (dpr_data.engines.local.worker_pool) against spawned workers.

    python pipelines/diagnostics/bench_worker_start.py [--workers 2] [--repeats 3] [--task PickCube-v1] [--markdown]

Each pool of `--workers` processes builds one ManiSkill state env per worker and resets it (what collect-demos,
convert-demos' replays, BC evaluation and the RL env processes do first), and the time until every worker is
ready is measured, `--repeats` pools in a row in one process: a spawned pool imports ManiSkill and torch in
every worker, every time; the forkserver imports them once, when it starts (the first pool pays that), and forks
ready workers for every pool after it. Prints seconds per pool and the ratio against spawn in the same run.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor

from dpr_data.tables import print_table

HOLD_S = 0.5  # each worker holds its task this long, so every worker takes one


def _build(task: str) -> None:
    global ENV
    from dpr_data.maniskill.runtime import make_env

    ENV = make_env(task, obs_mode="state", control_mode="pd_ee_delta_pose")
    ENV.reset(seed=0)


def _ready(_: int) -> int:
    time.sleep(HOLD_S)
    return os.getpid()


def _time_pool(make_pool, workers: int) -> float:
    t = time.perf_counter()
    with make_pool() as pool:
        pids = set(pool.map(_ready, range(workers)))
    if len(pids) != workers:
        raise SystemExit(f"bench_worker_start: {len(pids)} of {workers} workers took a task; raise HOLD_S")
    return time.perf_counter() - t - HOLD_S


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--task", default="PickCube-v1")
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown (for the README)")
    a = ap.parse_args()
    from dpr_data.engines.local import SIMULATOR, worker_pool

    spawn = [_time_pool(lambda: ProcessPoolExecutor(a.workers, mp_context=multiprocessing.get_context("spawn"),
                                                    initializer=_build, initargs=(a.task,)), a.workers)
             for _ in range(a.repeats)]
    fork = [_time_pool(lambda: worker_pool(a.workers, initializer=_build, initargs=(a.task,), preload=(SIMULATOR,)),
                       a.workers) for _ in range(a.repeats)]
    base = statistics.median(spawn[1:]) if len(spawn) > 1 else spawn[0]  # later pools against later pools
    rows = []
    for name, ts in (("spawn", spawn), ("forkserver (worker_pool)", fork)):
        later = statistics.median(ts[1:]) if len(ts) > 1 else ts[0]
        rows.append([name, f"{ts[0]:.1f}", f"{later:.1f}", f"{base / later:.2f}x"])
    print_table(["start method", "pool 1 (s)", "later pools, median (s)", "later pools vs spawn"], rows, a.markdown)
    print(f"({a.workers} workers, {a.task}, {a.repeats} pools each, {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
