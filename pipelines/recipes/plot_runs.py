"""Learning curves of training runs: success rate on held-out seeds against training progress and wall time, one
line per run, and a summary table (best, where it was reached, the first evaluation at the target).

    python pipelines/recipes/plot_runs.py RUN [RUN ...] [--label NAME ...] [--out curves.png] [--target 0.6] [--title T]

`dpr-train rl` runs (progress in env steps; a shipped expert's too: experts/PickCube-v1) or `dpr-train bc` runs
(progress in epochs), one kind per plot; bench_dapg.py draws its runs with the same code.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from dpr_models.curves import curve, plot_curves, print_summary, progress_key, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="dpr-train rl or dpr-train bc run folders")
    ap.add_argument("--label", nargs="+", help="a name per run (default: the folder's name)")
    ap.add_argument("--out", type=Path, default=Path("curves.png"))
    ap.add_argument("--target", type=float, default=0.9, help="the dashed line, and the table's 'env steps to' column")
    ap.add_argument("--title", help="default: the runs' task")
    a = ap.parse_args(argv)
    labels = a.label or [r.name for r in a.runs]
    if len(labels) != len(a.runs):
        ap.error(f"--label: {len(labels)} names for {len(a.runs)} runs")
    if len(set(labels)) != len(labels):
        ap.error(f"two runs named alike ({', '.join(labels)}): give each a --label")
    curves, tasks = {}, set()
    for run, name in zip(a.runs, labels):
        if not (run / "metrics.csv").is_file():
            print(f"plot_runs: error: {run}: no metrics.csv (not a dpr-train rl or bc run folder)", file=sys.stderr)
            return 1
        try:
            curves[name] = curve(run)
            key = progress_key(curves[name])
            [(int(r[key]), float(r["success_rate"])) for r in curves[name]]
        except (KeyError, TypeError, ValueError, csv.Error) as e:  # TypeError: a short (half-written) row
            print(f"plot_runs: error: {run / 'metrics.csv'}: not an rl or bc metrics file ({type(e).__name__}: {e})",
                  file=sys.stderr)
            return 1
        try:
            tasks.add(json.loads((run / "config.json").read_text()).get("task"))
        except (OSError, ValueError, AttributeError):  # the title is then the runs' names
            pass
    kinds = {progress_key(c) for c in curves.values() if c}
    if len(kinds) > 1:
        print("plot_runs: error: rl runs (env steps) and bc runs (epochs) cannot share a plot", file=sys.stderr)
        return 1
    print_summary([summary(n, c, a.target) for n, c in curves.items()], a.target, kinds.pop() if kinds else "env_steps")
    title = a.title or ", ".join(sorted(t for t in tasks if isinstance(t, str))) or ", ".join(labels)
    print(f"\ncurves: {plot_curves(curves, a.out, title, a.target)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
