"""The paper's experiment grid: methods x tasks x seeds (x with/without proprioception), one command, resumable.

    python pipelines/recipes/paper_table.py --preset demo  --out demo_out      # the built-in sample, minutes on a CPU
    python pipelines/recipes/paper_table.py --preset tiny  --out runs/tiny     # every method, still on a CPU
    python pipelines/recipes/paper_table.py --preset paper --out runs/paper --scannet SCANNET_OUT --demos DEMOS_OUT \\
        --supervised-weights resnet18-imagenet.pth                     # the paper's settings (GPU)

Stages (each a real `dpr-data` / `dpr-train` call, printed as its command line; finished ones are skipped,
interrupted ones resumed):
  1. data: the ScanNet shards (--scannet, or the built-in sample made and built in OUT/data/scannet) and the
     demos (--demos with <task>/ folders, or collect-demos into OUT/data/demos by the expert shipped in
     experts/<task>/, else ManiSkill's motion planner; --demo-expert motion-planning forces the planner)
  2. pretrain: one run per pretraining method in OUT/pretrain/<method>
  3. bc + online evaluation: OUT/bc/<task>/<method>-<proprio>-s<seed>
  4. results: OUT/results.csv (one row per run), OUT/table.md (Table I's layout: methods x tasks, mean +- std
     over seeds, the paper's number beside ours), OUT/plots/<task>.png (success rate against epoch)

Methods: scratch; supervised (a local ImageNet resnet18 file, --supervised-weights; skipped without it);
moco (MoCo v2), pixpro (PixPro), pri3d (Pri3D's 2D-2D branch, on frame pairs), dpr (each pretrained here on
the ScanNet shards); rgbd (RGBD fusion: a
4-channel encoder on RGB + depth, initialised like supervised when weights are given). --methods may add
instance (the BYOL-form instance loss alone) and pixcontrast (DPR's loss without the depth mask), ablations
outside the paper's table.
The paper's numbers (Tables I and III) are printed beside ours (PAPER_TABLE_I, PAPER_TABLE_III); Pri3D's row
shows the paper's number even where it was not run. The paper preset adds ManiSkill 2's soft-body tasks Fill-v0,
Hang-v0, Excavate-v0 from --ms2-dir files (trained, not evaluated: their simulator needs CUDA and ManiSkill 2)
and runs two seeds, as the paper does.
"""

from __future__ import annotations

import csv
import json
import logging
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from dpr_models.shipped import expert_for

# ManiSkill 2's soft-body tasks: their demos come from ManiSkill 2 files (--ms2-dir, convert-demos); ManiSkill 2's
# soft-body simulator needs CUDA and ManiSkill 2 itself, so their policies are trained here but not evaluated
MS2_SOFT_BODY = ("Fill-v0", "Hang-v0", "Excavate-v0")

log = logging.getLogger("paper_table")
METHODS = ("scratch", "supervised", "moco", "pixpro", "pri3d", "dpr", "rgbd")  # the paper's Table I rows
ABLATIONS = ("instance", "pixcontrast")
PRETRAINED = ("moco", "pixpro", "pri3d", "dpr", *ABLATIONS)
LABELS = {"scratch": "Scratch", "supervised": "ImageNet supervised", "moco": "MoCo v2", "pixpro": "PixPro",
          "dpr": "DPR (ours)", "rgbd": "RGBD fusion", "pri3d": "Pri3D", "instance": "Instance (BYOL form)",
          "pixcontrast": "PixContrast (DPR without depth)"}
# The paper's Table I (arXiv 2401.09038): success rates (%) with proprioception injected, keyed [method][task] by the
# paper's task names (its ManiSkill 2 tasks; ours are their ManiSkill 3 -v1 versions where they exist). The paper's
# MoCo, PixPro and supervised encoders were pretrained on ImageNet, Pri3D and DPR on ScanNet (ours: all on ScanNet).
PAPER_TASKS = ("PickCube", "StackCube", "PickSingleYCB", "Fill", "Hang", "Excavate")
PAPER_TABLE_I: dict[str, dict[str, float]] = {
    method: dict(zip(PAPER_TASKS, values)) for method, values in {
        "scratch": (45, 91.3, 35.7, 42.5, 83.2, 20.1),
        "supervised": (46.3, 92, 27.6, 61.3, 88.4, 19),
        "moco": (71.3, 91.3, 40.7, 46.9, 82.7, 14),
        "pixpro": (9.4, 90.1, 27.5, 67.5, 88.8, 13.6),
        "rgbd": (60.1, 90.1, 28.2, 48.8, 85.7, 19.4),
        "pri3d": (10.7, 90, 19.4, 57.4, 88.4, 17),
        "dpr": (94.4, 92.6, 43.8, 73.2, 88.8, 21.3),
    }.items()}
# Table III (proprioception injection), by proprio mode. Its caption says "average over six tasks", but its values
# equal Table I's Fill column (with state), so they are shown for Fill only.
PAPER_TABLE_III: dict[str, dict[str, dict[str, float]]] = {
    "none": {"moco": {"Fill": 46.9}, "pri3d": {"Fill": 57.4}, "dpr": {"Fill": 64.0}},
    "inject": {"moco": {"Fill": 50.7}, "pri3d": {"Fill": 61.3}, "dpr": {"Fill": 73.2}},
}
PAPER_DEMOS = {"PickCube": 1000, "StackCube": 1000, "PickSingleYCB": 6500, "Fill": 190, "Hang": 190, "Excavate": 190}


def paper_number(method: str, task: str, proprio: str) -> float | None:
    """The paper's success rate (%) for a grid cell: Table I with proprioception injected, Table III's Fill values
    without it; None where the paper reports none. `task` is an env id (PickCube-v1, Fill-v0, ...)."""
    name = task.split("-")[0]
    if proprio == "inject":
        return PAPER_TABLE_I.get(method, {}).get(name)
    return PAPER_TABLE_III.get(proprio, {}).get(method, {}).get(name)


@dataclass(frozen=True)
class Preset:
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    proprio: tuple[str, ...]
    seeds: tuple[int, ...]
    trajectories: int           # collect-demos per task (when --demos is not given)
    image_size: int             # of the collected demos
    pretrain: tuple[str, ...]   # extra dpr-train pretrain flags
    bc: tuple[str, ...]         # extra dpr-train bc flags
    sample_frames: int = 60     # frames per scene of the built-in ScanNet sample
    moco_queue: int = 65536     # moco's --queue-size (a CPU preset's few batches fill a small one)


PRESETS = {
    "demo": Preset(tasks=("PickCube-v1",), methods=("scratch", "dpr"), proprio=("inject",), seeds=(0,), trajectories=4,
                   image_size=64,
                   pretrain=("--epochs", "3", "--max-steps", "3", "--batch-size", "8", "--low-resolution", "64",
                             "--num-workers", "0", "--no-bf16"), moco_queue=64,
                   bc=("--epochs", "4", "--eval-every", "2", "--batch-size", "32", "--num-workers", "0", "--episodes",
                       "3", "--max-episode-steps", "100", "--save-videos", "1", "--video-format", "gif")),
    "tiny": Preset(tasks=("PickCube-v1",), methods=METHODS, proprio=("inject", "none"), seeds=(0,), trajectories=6,
                   image_size=64,
                   pretrain=("--epochs", "1", "--max-steps", "6", "--batch-size", "8", "--low-resolution", "64",
                             "--num-workers", "0", "--no-bf16"), moco_queue=64,
                   bc=("--epochs", "4", "--eval-every", "2", "--batch-size", "32", "--num-workers", "0", "--episodes",
                       "4", "--max-episode-steps", "100", "--workers", "2")),
    # the paper reports two runs per cell (--seeds to change)
    "paper": Preset(tasks=("PickCube-v1", "StackCube-v1", "PickSingleYCB-v1", *MS2_SOFT_BODY), methods=METHODS,
                    proprio=("inject", "none"), seeds=(0, 1), trajectories=1000, image_size=128,
                    pretrain=(), bc=("--epochs", "400", "--eval-every", "40", "--episodes", "100", "--workers", "8",
                                     "--end-at-success")),  # ManiSkill 2's protocol, the paper's
}


@dataclass(frozen=True)
class GridConfig:
    """Run the experiment grid and write results.csv, table.md and plots/."""

    out: Path
    """Grid folder (data/, pretrain/, bc/, results.csv, table.md, plots/)."""
    preset: Literal["demo", "tiny", "paper"] = "demo"
    """Sizes of everything: demo and tiny finish on a CPU; paper is the paper's settings."""
    tasks: tuple[str, ...] = ()
    """ManiSkill tasks (empty: the preset's)."""
    methods: tuple[str, ...] = ()
    """Subset of scratch, supervised, moco, pixpro, dpr, rgbd, or the ablations instance, pixcontrast (empty: the
    preset's)."""
    seeds: tuple[int, ...] = ()
    """BC seeds (empty: the preset's)."""
    scannet: Path | None = None
    """A build-scannet output (default: the built-in sample, built in OUT/data/scannet)."""
    demos: Path | None = None
    """A folder of demos task folders <task>/ (default: collect-demos into OUT/data/demos)."""
    supervised_weights: Path | None = None
    """A local torchvision resnet18 ImageNet state dict (.pth or .safetensors); without it 'supervised' is skipped."""
    ms2_dir: Path | None = None
    """A folder of ManiSkill 2 files replayed with ManiSkill 2's own tool (rgbd, pd_ee_delta_pose), one <Task>*.h5
    per soft-body task (Fill-v0, Hang-v0, Excavate-v0): converted into the demos; a soft-body task without one
    (and not in --demos) is skipped with a line saying so."""
    demo_expert: Literal["shipped", "motion-planning"] = "shipped"
    """Who collects the demos (without --demos): the state expert shipped in experts/<task>/ where there is one
    (the paper's data came from DAPG experts), else ManiSkill's motion planner."""
    bc_args: str = ""
    """Extra `dpr-train bc` flags after the preset's (the last of a repeated flag wins): --bc-args="--epochs 10"."""
    pretrain_args: str = ""
    """Extra `dpr-train pretrain` flags after the preset's, as one string."""
    table_only: bool = False
    """Only gather finished runs into results.csv, table.md and plots."""


def _call(prog: str, args: list[str]) -> None:
    """Run a dpr-data / dpr-train subcommand in this process, after printing its command line."""
    print(f"$ {prog} {shlex.join(args)}", flush=True)
    if prog == "dpr-data":
        from dpr_data.cli import main
    else:
        from dpr_models.cli import main
    code = main(args)
    if code:
        raise SystemExit(f"paper_table: `{prog} {args[0]}` failed (exit {code}); rerun to resume")


def _steps_done(run: Path) -> dict | None:
    state = run / "checkpoints" / "last" / "state.json"
    return json.loads(state.read_text()) if state.exists() else None


def _finished(run: Path, args: list[str]) -> bool:
    """Has `run` finished with exactly these arguments? (Another run's folder is refused, not reused.)"""
    done = run / "done.json"
    if not done.exists():
        return False
    if json.loads(done.read_text()).get("args") != args:
        raise SystemExit(f"paper_table: {run} finished with other arguments (see its done.json); choose another --out")
    return True


def _run(prog: str, run: Path, args: list[str], meta: dict) -> None:
    """Run (or resume) one stage into `run` unless it finished with the same arguments; then mark it done."""
    if _finished(run, args):
        return
    _call(prog, [*args, *(["--resume"] if _steps_done(run) else [])])
    (run / "done.json").write_text(json.dumps({**meta, "args": args}))


def soft_body_demos(cfg: GridConfig, demos: Path, tasks: tuple[str, ...]) -> tuple[str, ...]:
    """The tasks that have demos: ManiSkill 2 soft-body tasks converted from --ms2-dir (unless --demos holds them),
    the others as given; a soft-body task with neither is skipped, said in one line."""
    kept = []
    for task in tasks:
        if task not in MS2_SOFT_BODY or (demos / task / "manifest.json").exists():
            kept.append(task)
            continue
        files = sorted(cfg.ms2_dir.glob(f"{task}*.h5")) if cfg.ms2_dir else []
        if len(files) > 1:
            raise SystemExit(f"paper_table: {cfg.ms2_dir}: several {task} files ({', '.join(f.name for f in files)}); "
                             "keep one")
        if not files:
            print(f"paper_table: skipping {task} (no ManiSkill 2 file for it: --ms2-dir)", flush=True)
            continue
        _call("dpr-data", ["convert-demos", str(files[0]), "--out", str(demos), "--depth"])
        kept.append(task)
    return tuple(kept)


def data_stage(cfg: GridConfig, p: Preset, tasks: tuple[str, ...], methods: tuple[str, ...]) -> tuple[Path, Path]:
    data = cfg.out / "data"
    scannet = cfg.scannet
    if scannet is None and any(m in PRETRAINED for m in methods):
        scannet = data / "scannet"
        if not (data / "source" / "scans").is_dir():
            _call("dpr-data", ["make-sample", str(data / "source"), "--frames", str(p.sample_frames)])
        _call("dpr-data", ["build-scannet", str(data / "source"), str(scannet)])  # up to date: returns at once
    demos = cfg.demos
    if demos is None:
        demos = data / "demos"
        depth = ["--depth"] if "rgbd" in methods else []
        for task in (t for t in tasks if t not in MS2_SOFT_BODY):
            expert = expert_for(task) if cfg.demo_expert == "shipped" else None
            _call("dpr-data", ["collect-demos", "--task", task, "--out", str(demos), "--num-trajectories",
                               str(p.trajectories), "--image-size", str(p.image_size), *depth, "--workers", "1",
                               *(["--expert", expert] if expert else [])])
    return scannet, demos


def pretrain_stage(cfg: GridConfig, p: Preset, scannet: Path, methods: tuple[str, ...]) -> dict[str, Path]:
    runs = {}
    for method in (m for m in PRETRAINED if m in methods):
        run = runs[method] = cfg.out / "pretrain" / method
        queue = ["--queue-size", str(p.moco_queue)] if method == "moco" else []
        _run("dpr-train", run, ["pretrain", "--data", str(scannet), "--out", str(run), "--method", method, *p.pretrain,
                                *queue, *shlex.split(cfg.pretrain_args)], {"method": method})
    return runs


def encoder_args(method: str, cfg: GridConfig, pretrained: dict[str, Path]) -> list[str] | None:
    if method == "scratch":
        return ["--encoder", "scratch"]
    if method in PRETRAINED:
        return ["--encoder", str(pretrained[method])]
    weights = ["--encoder", str(cfg.supervised_weights)] if cfg.supervised_weights else None
    if method == "supervised":
        return weights
    return [*(weights or ["--encoder", "scratch"]), "--rgbd"]  # rgbd


def bc_stage(cfg: GridConfig, p: Preset, demos: Path, tasks, methods, seeds, pretrained) -> None:
    for task in tasks:
        for method in methods:
            enc = encoder_args(method, cfg, pretrained)
            if enc is None:
                print(f"paper_table: skipping {method} (no --supervised-weights file)", flush=True)
                continue
            for proprio in p.proprio:
                for seed in seeds:
                    run = run_dir(cfg, task, method, proprio, seed)
                    args = ["bc", "--demos", str(demos / task), "--out", str(run), *enc, "--proprio", proprio,
                            "--seed", str(seed), *p.bc, *shlex.split(cfg.bc_args)]
                    if task in MS2_SOFT_BODY:  # trained, not evaluated: ManiSkill 2's soft bodies need CUDA
                        args += ["--eval-every", "0"]
                    _run("dpr-train", run, args, {"task": task, "method": method, "proprio": proprio, "seed": seed})


def run_dir(cfg: GridConfig, task: str, method: str, proprio: str, seed: int) -> Path:
    return cfg.out / "bc" / task / f"{method}-{proprio}-s{seed}"


def gather(cfg: GridConfig) -> list[dict]:
    rows = []
    for done in sorted((cfg.out / "bc").glob("*/*/done.json")):
        run = done.parent
        meta = json.loads(done.read_text())
        best = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else {}
        curve = [json.loads(f.read_text()) for f in sorted((run / "evals").glob("epoch-*.json"))]
        epoch = best.get("epoch")
        rows.append({**meta, "success_rate": best.get("success_rate"), "success_at_end": best.get("success_at_end"),
                     "best_epoch": None if epoch is None else epoch + 1, "episodes": best.get("episodes"),
                     "curve": [(e["epoch"], e["success_rate"]) for e in curve], "run": str(run)})
    return rows


def _cell(values: list[float]) -> str:
    if not values:
        return "-"
    v = 100 * np.asarray(values)
    return f"{v.mean():.1f}" + (f" ± {v.std(ddof=1):.1f}" if len(v) > 1 else "")  # sample std over seeds


def write_results(cfg: GridConfig, rows: list[dict]) -> None:
    out = cfg.out
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["task", "method", "proprio", "seed", "success_rate", "success_at_end", "best_epoch",
                               "episodes", "run"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tasks = sorted({r["task"] for r in rows})
    lines = ["| Method | Proprio | " + " | ".join(f"{t} (ours) | {t} (paper)" for t in tasks) + " |",
             "|---|---|" + "---|---|" * len(tasks)]
    for method in (*METHODS, *ABLATIONS):
        for proprio in ("inject", "concat", "none"):
            mine = [r for r in rows if r["method"] == method and r["proprio"] == proprio]
            if not mine and not (method == "pri3d" and proprio == "inject"):
                continue
            cells = []
            for t in tasks:
                vals = [r["success_rate"] for r in mine if r["task"] == t and r["success_rate"] is not None]
                paper = paper_number(method, t, proprio)
                trained = t in MS2_SOFT_BODY and any(r["task"] == t for r in mine)
                cells += ["trained, not evaluated" if trained and not vals else _cell(vals),
                          "-" if paper is None else f"{paper:.1f}"]
            lines.append(f"| {LABELS[method]} | {proprio} | " + " | ".join(cells) + " |")
    n_eps = sorted({r["episodes"] for r in rows if r["episodes"]})
    lines += ["", f"Success rate (%, success_once: solved at any step, ManiSkill 2's criterion) of the best online "
                  f"evaluation of each run, mean ± sample std over seeds; {', '.join(map(str, n_eps))} evaluation "
                  "episodes per run, on reset seeds disjoint from the demos' (the best of a run is chosen on the same "
                  "episodes it is reported on, as the paper's protocol of keeping the best checkpoint does: an "
                  f"optimistic estimate). Preset: {cfg.preset}. Paper columns: Table I of arXiv 2401.09038 (ManiSkill 2 "
                  "tasks; MoCo, PixPro and supervised pretrained on ImageNet, Pri3D and DPR on ScanNet; ours are all "
                  "pretrained on ScanNet) and, without proprioception, its Table III (Fill only); '-': "
                  "the paper reports none. Fill-v0, Hang-v0, Excavate-v0 (ManiSkill 2 soft-body tasks): policies "
                  "trained on converted ManiSkill 2 demos; evaluating them needs ManiSkill 2's soft-body simulator "
                  "(CUDA), which this toolkit does not run."]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    plot(cfg, rows, tasks)


def plot(cfg: GridConfig, rows: list[dict], tasks: list[str]) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (cfg.out / "plots").mkdir(exist_ok=True)
    for task in tasks:
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        for method in (*METHODS, *ABLATIONS):
            for proprio in ("inject", "concat", "none"):
                runs = [r for r in rows if r["task"] == task and r["method"] == method and r["proprio"] == proprio]
                curves = [dict(r["curve"]) for r in runs if r["curve"]]
                if not curves:
                    continue
                epochs = sorted(set.intersection(*(set(c) for c in curves)))
                mean = [100 * np.mean([c[e] for c in curves]) for e in epochs]
                ax.plot([e + 1 for e in epochs], mean, marker="o", label=f"{LABELS[method]} ({proprio})",
                        linestyle="-" if proprio == "inject" else "--")
        ax.set(title=f"{task}: success rate during BC", xlabel="epoch", ylabel="success rate (%)", ylim=(-5, 105))
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a task trained but not evaluated has no curve
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(cfg.out / "plots" / f"{task}.png")
        plt.close(fig)


def main(cfg: GridConfig) -> int:
    logging.basicConfig(level=logging.WARNING)
    p = PRESETS[cfg.preset]
    tasks, methods, seeds = cfg.tasks or p.tasks, cfg.methods or p.methods, cfg.seeds or p.seeds
    unknown = [m for m in methods if m not in (*METHODS, *ABLATIONS)]
    if unknown:
        print(f"paper_table: error: unknown method {unknown[0]!r} (choose from {', '.join((*METHODS, *ABLATIONS))})",
              file=sys.stderr)
        return 2
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "grid.json").write_text(json.dumps({"config": {k: str(v) if isinstance(v, Path) else v for k, v in
                                                              vars(cfg).items()}, "preset": vars(p)}, indent=1))
    if not cfg.table_only:
        scannet, demos = data_stage(cfg, p, tasks, methods)
        tasks = soft_body_demos(cfg, demos, tasks)
        pretrained = pretrain_stage(cfg, p, scannet, methods) if scannet else {}
        bc_stage(cfg, p, demos, tasks, methods, seeds, pretrained)
    rows = gather(cfg)
    write_results(cfg, rows)
    print((cfg.out / "table.md").read_text())
    print(f"results: {cfg.out / 'results.csv'}, {cfg.out / 'table.md'}, plots in {cfg.out / 'plots'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(GridConfig)))

