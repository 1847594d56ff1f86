"""Rendering env rebuilds in one process: `dpr_data.maniskill.runtime.make_env` (which keeps SAPIEN's renderer for
the process's life) against plain `gym.make`.

    python pipelines/diagnostics/bench_env_rebuild.py [--rebuilds 3] [--task PickCube-v1] [--image-size 128] [--markdown]

Each approach runs in a fresh process: it builds a camera env (`obs_mode="rgb"`, the recording env's kind), takes
its first observation, closes and frees it, `--rebuilds` times in a row, as BC training's in-process evaluation
every N epochs, several evaluations in one notebook, or one test after another do. SAPIEN frees its renderer with a process's last env
and computes its BRDF lookup table again for the next env's first picture (on lavapipe, seconds of CPU); the
kept renderer pays that once. Prints seconds for the first build and the median of the later ones, and the
ratio of the later ones against gym.make's, measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from dpr_data.tables import print_table


def _child(approach: str, task: str, size: int, rebuilds: int) -> None:
    import gc
    import time

    from dpr_data.maniskill.runtime import check_task, make_env

    check_task(task)  # the simulator's environment, its tasks registered
    import gymnasium as gym

    kw = dict(obs_mode="rgb", control_mode="pd_ee_delta_pose", sim_backend="physx_cpu",
              sensor_configs=dict(width=size, height=size, shader_pack="minimal"))
    times = []
    for _ in range(rebuilds):
        t = time.perf_counter()
        env = make_env(task, **kw) if approach == "make_env" else gym.make(task, **kw)
        env.reset(seed=0)
        times.append(time.perf_counter() - t)
        env.close()
        del env
        gc.collect()
    print(json.dumps(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rebuilds", type=int, default=3)
    ap.add_argument("--task", default="PickCube-v1")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown (for the README)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.rebuilds < 2:
        ap.error("--rebuilds must be at least 2 (the first build pays the renderer's start in both)")
    if a.child:
        _child(a.child, a.task, a.image_size, a.rebuilds)
        return 0
    runs = {}
    for approach in ("gym.make", "make_env"):
        r = subprocess.run([sys.executable, __file__, "--child", approach, "--task", a.task, "--rebuilds",
                            str(a.rebuilds), "--image-size", str(a.image_size)], capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"bench_env_rebuild: the {approach} run failed: {(r.stderr.strip().splitlines() or [''])[-1]}")
        runs[approach] = json.loads(r.stdout.strip().splitlines()[-1])
    base = statistics.median(runs["gym.make"][1:])
    rows = [[name if name == "gym.make" else "make_env (renderer kept)", f"{ts[0]:.1f}",
             f"{statistics.median(ts[1:]):.2f}", f"{base / statistics.median(ts[1:]):.1f}x"]
            for name, ts in runs.items()]
    print_table(["env builder", "first build (s)", "later builds, median (s)", "later builds vs gym.make"], rows,
                a.markdown)
    print(f"({a.task}, rgb {a.image_size} px, {a.rebuilds} builds each in a fresh process, {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
