"""Learning curves of run folders (`dpr-train rl` / `dpr-train bc`): each run's evaluated metrics.csv rows, a
summary of them (best, where it was reached, the first evaluation at a target) and a plot of success rate against
progress and wall time. pipelines/recipes/plot_runs.py and pipelines/benchmarks/bench_dapg.py draw with it."""

from __future__ import annotations

import csv
from pathlib import Path

from dpr_data.tables import print_table

COLUMNS = ("env_steps", "seconds", "success_rate")  # an rl run's metrics.csv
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
