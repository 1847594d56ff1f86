"""Benchmark of the experts on one task: BC only, RL from scratch and demo-augmented RL, the same demos, seeds
and budget; success rate on held-out seeds against env steps and wall time.

    python pipelines/benchmarks/bench_dapg.py [--task PickCube-v1] [--demos DIR] [--trajectories 100] [--budget 1000000]
                                   [--algos dapg ppo rlpd sac] [--work bench_out/dapg] [--workers 2]
                                   [--eval-episodes 100] [--rl-args "--init-log-std -0.5"] [--report-only]

Demos: --demos, else --trajectories motion-planned demos collected into WORK/demos (split 8/1/1: 80 train).
Each algorithm is one `dpr-train rl --algo A` run in WORK/<algo> (rerunning resumes each to the budget, so
the benchmark can be stopped and continued); BC only is the dapg run's iteration 0 (its warm start, evaluated before
any RL). Prints one row per algorithm and writes WORK/curves.png (success rate against env steps and hours).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

from dpr_models.curves import curve, plot_curves, print_summary, summary

TARGET = 0.9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="PickCube-v1")
    ap.add_argument("--demos", type=Path, help="a demos task folder (default: collect --trajectories into WORK/demos)")
    ap.add_argument("--trajectories", type=int, default=100)
    ap.add_argument("--budget", type=int, default=1_000_000, help="env steps per RL run")
    ap.add_argument("--algos", nargs="+", default=["dapg", "ppo", "rlpd", "sac"])
    ap.add_argument("--workers", type=int, default=2, help="env processes of the on-policy runs (off-policy: 1)")
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--max-episode-steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("bench_out/dapg"))
    ap.add_argument("--rl-args", default="", help='extra dpr-train rl flags for every run, e.g. "--init-log-std -0.5"')
    ap.add_argument("--report-only", action="store_true", help="print and plot the runs as they are")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    demos = a.demos
    if demos is None:
        demos = a.work / "demos" / a.task
        if not (demos / "manifest.json").exists() and not a.report_only:
            subprocess.run([sys.executable, "-m", "dpr_data.cli", "collect-demos", "--task", a.task, "--num-trajectories",
                            str(a.trajectories), "--out", str(a.work / "demos"), "--workers", "2", "--seed",
                            str(a.seed)], check=True)
    runs = {algo: a.work / algo for algo in a.algos}
    if not a.report_only:
        for algo, run in runs.items():
            on_policy = algo in ("dapg", "ppo")
            cmd = [sys.executable, "-m", "dpr_models.cli", "rl", "--task", a.task, "--demos", str(demos), "--out",
                   str(run), "--algo", algo, "--total-env-steps", str(a.budget), "--max-episode-steps",
                   str(a.max_episode_steps), "--eval-episodes", str(a.eval_episodes), "--seed", str(a.seed),
                   "--workers", str(a.workers if on_policy else 1),
                   "--steps-per-iteration", "4000" if on_policy else "2000", "--eval-every", "10", *shlex.split(a.rl_args)]
            if (run / "checkpoints" / "last").exists():
                cmd.append("--resume")
            print("$", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
    rows = []
    if "dapg" in runs:
        bc = curve(runs["dapg"])[:1]
        rows.append(summary("BC only (dapg iteration 0)", bc, TARGET))
    names = {"dapg": "DAPG (PPO + demo term)", "ppo": "PPO from scratch", "rlpd": "RLPD (SAC + demo batches + demo term)",
             "sac": "SAC from scratch"}
    for algo, run in runs.items():
        rows.append(summary(names.get(algo, algo), curve(run), TARGET))
    print(f"\n{a.task}, success rate on held-out seeds (target {TARGET:.0%})")
    print_summary(rows, TARGET)
    out = plot_curves({names.get(algo, algo): curve(run) for algo, run in runs.items()}, a.work / "curves.png", a.task,
                      TARGET)
    print(f"\ncurves: {out}")


if __name__ == "__main__":
    main()
