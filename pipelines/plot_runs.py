"""Learning curves of training runs: success rate on held-out seeds against training progress and wall time, one
line per run, and a summary table (best, where it was reached, the first evaluation at the target).

    python pipelines/plot_runs.py RUN [RUN ...] [--label NAME ...] [--out curves.png] [--target 0.6] [--title T]

`dpr-train dapg` runs (progress in env steps; a shipped expert's too: experts/PickCube-v1) or `dpr-train bc` runs
(progress in epochs), one kind per plot; bench_dapg.py draws its runs with the same code.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from dpr_data.tables import print_table

COLUMNS = ("env_steps", "seconds", "success_rate")  # a dapg run's metrics.csv
BC_COLUMNS = ("epoch", "success_rate")  # a bc run's (runs from before its `seconds` column plot without hours)
PROGRESS = {"env_steps": ("env steps", 1e6, "env steps (millions)"), "epochs": ("epochs", 1, "epochs")}


def curve(run: Path) -> list[dict]:
    """The run's evaluated rows (metrics.csv rows with a success rate), each with its progress (`env_steps`, or
    `epochs` done for a bc run); [] before its first. A running run's half-written last row is left out."""
    if not (run / "metrics.csv").exists():
        return []
    with open(run / "metrics.csv", newline="") as f:
        reader = csv.DictReader(f)
        names = reader.fieldnames or []
        bc = "env_steps" not in names and "epoch" in names
        missing = [k for k in (BC_COLUMNS if bc else COLUMNS) if k not in names]
        if missing:
            raise ValueError(f"no {', '.join(missing)} column")
        rows = [r for r in reader if r["success_rate"] not in ("", None)]  # None: a row being written, skipped
    for r in rows:
        if bc and r.get("epoch") is not None:
            r["epochs"] = str(int(r["epoch"]) + 1)
    return rows


def progress_key(rows: list[dict]) -> str:
    return "epochs" if rows and "epochs" in rows[0] else "env_steps"


def summary(name: str, rows: list[dict], target: float) -> dict:
    if not rows:
        return {"approach": name, "evals": 0}
    key = progress_key(rows)
    best = max(rows, key=lambda r: (float(r["success_rate"]), -int(r[key])))
    hit = next((r for r in rows if float(r["success_rate"]) >= target), None)
    hours = lambda r: float(r["seconds"]) / 3600 if r.get("seconds") not in ("", None) else None  # noqa: E731
    return {"approach": name, "evals": len(rows), "best": float(best["success_rate"]),
            "best_steps": int(best[key]), "best_hours": hours(best),
            "target_steps": int(hit[key]) if hit else None,
            "last_steps": int(rows[-1][key]), "last_hours": hours(rows[-1])}


def print_summary(rows: list[dict], target: float, key: str = "env_steps") -> None:
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    unit = PROGRESS[key][0]
    print_table(["approach", "evals", "best", f"{unit} at best", "hours at best", f"{unit} to {target:.0%}",
                 f"{unit} run", "hours run"],
                [[r["approach"], str(r["evals"]), fmt(r.get("best"), ".0%"), fmt(r.get("best_steps"), ","),
                  fmt(r.get("best_hours"), ".2f"), fmt(r.get("target_steps"), ",") if r.get("evals") else "-",
                  fmt(r.get("last_steps"), ","), fmt(r.get("last_hours"), ".2f")] for r in rows], markdown=True)


def plot_curves(curves: dict[str, list[dict]], out: Path, title: str, target: float) -> Path:
    """Success rate against env steps (left) and hours (right), one line per named curve; written to `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    progress = progress_key(next((c for c in curves.values() if c), []))
    _, scale0, xlabel = PROGRESS[progress]
    for name, c in curves.items():
        if not c:
            continue
        for ax, key, scale in ((axes[0], progress, scale0), (axes[1], "seconds", 3600)):
            pts = [(float(r[key]) / scale, float(r["success_rate"])) for r in c if r.get(key) not in ("", None)]
            ax.plot([x for x, _ in pts], [y for _, y in pts], marker=".", label=name)
    for ax, label in zip(axes, (xlabel, "wall time (hours, this machine)")):
        ax.axhline(target, color="grey", ls="--", lw=0.8)
        ax.set(xlabel=label, ylabel="success rate (held-out seeds)", ylim=(-0.02, 1.02), title=title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="dpr-train dapg or dpr-train bc run folders")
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
            print(f"plot_runs: error: {run}: no metrics.csv (not a dpr-train dapg or bc run folder)", file=sys.stderr)
            return 1
        try:
            curves[name] = curve(run)
            key = progress_key(curves[name])
            [(int(r[key]), float(r["success_rate"])) for r in curves[name]]
        except (KeyError, TypeError, ValueError, csv.Error) as e:  # TypeError: a short (half-written) row
            print(f"plot_runs: error: {run / 'metrics.csv'}: not a dapg or bc metrics file ({type(e).__name__}: {e})",
                  file=sys.stderr)
            return 1
        try:
            tasks.add(json.loads((run / "config.json").read_text()).get("task"))
        except (OSError, ValueError, AttributeError):  # the title is then the runs' names
            pass
    kinds = {progress_key(c) for c in curves.values() if c}
    if len(kinds) > 1:
        print("plot_runs: error: dapg runs (env steps) and bc runs (epochs) cannot share a plot", file=sys.stderr)
        return 1
    print_summary([summary(n, c, a.target) for n, c in curves.items()], a.target, kinds.pop() if kinds else "env_steps")
    title = a.title or ", ".join(sorted(t for t in tasks if isinstance(t, str))) or ", ".join(labels)
    print(f"\ncurves: {plot_curves(curves, a.out, title, a.target)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
