"""Benchmark of `dpr-data collect-demos` against ManiSkill's own pipeline, in one run on one machine.

    python pipelines/benchmarks/bench_collect_demos.py [--task StackCube-v1] [--trajectories 4]

StackCube-v1's default robot carries both cameras (base and hand, 128x128), so both pipelines render two
views. Steps/s counts the recorded steps of the final pd_ee_delta_pose trajectories.
- ManiSkill: `python -m mani_skill.examples.motionplanning.panda.run -e TASK -n N --only-count-success -b cpu`
  (state only), then `python -m mani_skill.trajectory.replay_trajectory -o rgb -c pd_ee_delta_pose -b physx_cpu
  --save-traj` (renders). Its run.py asks for SAPIEN's "default" shader pack, which the replay inherits.
- dpr: `dpr-data collect-demos --task TASK --num-trajectories N`, with 1 and 2 workers; with ManiSkill's
  sensor default shader ("minimal") and with --shader default (the same pack as ManiSkill's pipeline).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py

from dpr_data.tables import print_table


def timed(cmd: list[str], env: dict | None = None) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    return time.perf_counter() - t0


def maniskill_pipeline(task: str, n: int, work: Path) -> tuple[int, float]:
    env = {**os.environ}
    from dpr_data.maniskill.runtime import prepare

    prepare()
    env.update({k: os.environ[k] for k in ("MS_ASSET_DIR", "MS_SKIP_ASSET_DOWNLOAD_PROMPT", "VK_ICD_FILENAMES") if k in os.environ})
    rec = work / "maniskill"
    t = timed([sys.executable, "-m", "mani_skill.examples.motionplanning.panda.run", "-e", task, "-n", str(n),
               "--only-count-success", "-b", "cpu", "--record-dir", str(rec), "--traj-name", "bench"], env)
    h5 = rec / task / "motionplanning" / "bench.h5"
    t += timed([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(h5), "-o", "rgb",
                "-c", "pd_ee_delta_pose", "-b", "physx_cpu", "--save-traj"], env)
    out = h5.with_name("bench.rgb.pd_ee_delta_pose.physx_cpu.h5")
    with h5py.File(out) as f:
        steps = sum(len(f[k]["actions"]) for k in f)
    return steps, t


def dpr(task: str, n: int, work: Path, workers: int, shader: str) -> tuple[int, float]:
    out = work / f"dpr-{workers}-{shader}"
    t = timed([sys.executable, "-m", "dpr_data.cli", "collect-demos", "--task", task, "--num-trajectories", str(n),
               "--out", str(out), "--workers", str(workers), "--shader", shader, "--no-progress"])
    m = json.loads((out / task / "manifest.json").read_text())
    return sum(r["num_samples"] for r in m["splits"].values()), t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="StackCube-v1")
    ap.add_argument("--trajectories", type=int, default=4)
    ap.add_argument("--work", type=Path, default=Path("bench_out/collect"))
    a = ap.parse_args()
    shutil.rmtree(a.work, ignore_errors=True)
    a.work.mkdir(parents=True)
    runs = [
        ("ManiSkill: motion planner + replay_trajectory (1 process)", 1, lambda: maniskill_pipeline(a.task, a.trajectories, a.work)),
        ("dpr collect-demos --shader default, 1 worker", 1, lambda: dpr(a.task, a.trajectories, a.work, 1, "default")),
        ("dpr collect-demos, 1 worker", 1, lambda: dpr(a.task, a.trajectories, a.work, 1, "minimal")),
        ("dpr collect-demos, 2 workers", 2, lambda: dpr(a.task, a.trajectories, a.work, 2, "minimal")),
    ]
    rows = []
    for name, cores, fn in runs:
        steps, seconds = fn()
        rows.append({"approach": name, "steps": steps, "seconds": seconds, "steps_per_s": steps / seconds,
                     "per_core": steps / seconds / cores})
    base = rows[0]["per_core"]
    print(f"{a.task}, {a.trajectories} trajectories, two 128x128 cameras, {len(os.sched_getaffinity(0))} cores")
    print_table(["approach", "steps", "s", "steps/s", "per core", "vs ManiSkill"],
                [[r["approach"], f"{r['steps']}", f"{r['seconds']:.1f}", f"{r['steps_per_s']:.2f}", f"{r['per_core']:.2f}",
                  f"{r['per_core'] / base:.2f}x"] for r in rows])
    (a.work / "bench_collect_demos.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
