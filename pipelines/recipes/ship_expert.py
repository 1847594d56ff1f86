"""Copy the small part of a training run that acting needs into experts/ (committed with the repo).

    python pipelines/recipes/ship_expert.py RUN [--dest experts]

A `dpr-train rl` run -> experts/<task>/: config.json, metrics.csv, eval.json (the best held-out evaluation),
dataset/ (the demos' manifest, stats and index: held-out seeds), checkpoints/best/{policy.safetensors, config.json,
state.json} as a plain folder. Left out: the value/critic weights, optimizer and RNG states, replay chunks,
TensorBoard events and the other checkpoints (a shipped expert acts; it is not resumed). Its configs name the demos
as `dataset` and leave out where and how the run ran (dpr_models.rl.config.MACHINE: out, progress, resume).

A `dpr-train bc` run -> experts/<task>-bc/: the same files, evals/ (every online evaluation), and
checkpoints/best/model.safetensors in half precision (float16: half the bytes; `dpr-train eval` and
`collect-demos --expert policy:` load it into the float32 policy; the run's own evaluations were of its float32
weights). The configs name the demos as `dataset` (the copy beside them), a pretrained encoder by its file name
alone (its weights are in the checkpoint), and leave out where and how the run ran (dpr_models.bc.config.MACHINE:
out, progress, resume, device, the feature cache's folder); the evaluations name their checkpoint relative to the
folder.

Reshipping replaces the folder but keeps its hand-written files (KEPT: recipe.sh, the commands that made it).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

KEPT = ("recipe.sh",)  # written by hand beside a shipped expert, not by the run: a reship keeps them


def _rl_config(cfg: dict) -> dict:
    from dpr_models.rl.config import MACHINE

    return {**{k: v for k, v in cfg.items() if k not in MACHINE}, "demos": "dataset"}


def _bc_config(cfg: dict) -> dict:
    from dpr_models.bc.config import MACHINE

    out = {**{k: v for k, v in cfg.items() if k not in MACHINE}, "demos": "dataset"}
    enc = out.get("policy", {}).get("encoder")
    if enc not in (None, "scratch", "random"):
        out["policy"] = {**out["policy"], "encoder": Path(enc).name}
    return out


def _relative_eval(path: Path) -> None:
    res = json.loads(path.read_text())
    res["checkpoint"] = f"checkpoints/{Path(res['checkpoint']).name}"
    res["videos"] = [Path(v).name for v in res.get("videos", [])]
    path.write_text(json.dumps(res, indent=1))


def _half(src: Path, dst: Path) -> None:
    """The floating-point tensors of a safetensors file in float16 (integer buffers as they are)."""
    from safetensors.torch import load_file, save_file

    state = load_file(str(src))
    save_file({k: v.half() if v.is_floating_point() else v for k, v in state.items()}, str(dst))


def ship(run: Path, dest: Path) -> Path:
    cfg = json.loads((run / "config.json").read_text())
    best = (run / "checkpoints" / "best").resolve()
    bc = "spec" in cfg and "policy" in cfg
    weights = "model.safetensors" if bc else "policy.safetensors"
    if not (bc or cfg.get("kind") == "dpr-rl-expert") or not (best / weights).is_file():
        raise SystemExit(f"{run}: not a dpr-train rl or bc run with a best checkpoint")
    if bc and not (run / "dataset" / "manifest.json").is_file():
        raise SystemExit(f"{run}: no dataset/manifest.json (the demos' metadata a bc run keeps)")
    name = f"{json.loads((run / 'dataset' / 'manifest.json').read_text())['task']}-bc" if bc else cfg.get("task")
    out = dest / name
    tmp = dest / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "checkpoints" / "best").mkdir(parents=True)
    (tmp / "dataset").mkdir()
    for f in ("config.json", "metrics.csv", "eval.json"):
        shutil.copyfile(run / f, tmp / f)
    for f in ("manifest.json", "stats.json", "index.parquet"):
        if (run / "dataset" / f).exists():
            shutil.copyfile(run / "dataset" / f, tmp / "dataset" / f)
    for f in ("config.json", "state.json") + (() if bc else (weights,)):
        shutil.copyfile(best / f, tmp / "checkpoints" / "best" / f)
    if bc:
        _half(best / weights, tmp / "checkpoints" / "best" / weights)
        shutil.copytree(run / "evals", tmp / "evals")
        for f in (tmp / "eval.json", *(tmp / "evals").glob("*.json")):
            _relative_eval(f)
    for f in (tmp / "config.json", tmp / "checkpoints" / "best" / "config.json"):
        shipped = _bc_config if bc else _rl_config
        f.write_text(json.dumps(shipped(json.loads(f.read_text())), indent=1, sort_keys=True))
    for f in KEPT:
        if (out / f).is_file():
            shutil.copy2(out / f, tmp / f)
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--dest", type=Path, default=Path(__file__).resolve().parents[2] / "experts")
    a = ap.parse_args()
    print(ship(a.run, a.dest))


if __name__ == "__main__":
    main()
