"""Copy the small part of a `dpr-train dapg` run that an expert needs into experts/<task>/ (committed with the repo).

    python pipelines/ship_expert.py RUN [--dest experts]

Kept: config.json, metrics.csv, eval.json (the best held-out evaluation), dataset/ (the demos' manifest, stats and
index: held-out seeds), checkpoints/best/{policy.safetensors, config.json, state.json} as a plain folder. Left
out: the value/critic weights, optimizer and RNG states, replay chunks, TensorBoard events and the other
checkpoints (a shipped expert acts; it is not resumed).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def ship(run: Path, dest: Path) -> Path:
    cfg = json.loads((run / "config.json").read_text())
    best = (run / "checkpoints" / "best").resolve()
    if cfg.get("kind") != "dpr-rl-expert" or not (best / "policy.safetensors").is_file():
        raise SystemExit(f"{run}: not a dpr-train dapg run with a best checkpoint")
    out = dest / cfg["task"]
    tmp = dest / f".{cfg['task']}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "checkpoints" / "best").mkdir(parents=True)
    (tmp / "dataset").mkdir()
    for name in ("config.json", "metrics.csv", "eval.json"):
        shutil.copyfile(run / name, tmp / name)
    for name in ("manifest.json", "stats.json", "index.parquet"):
        if (run / "dataset" / name).exists():
            shutil.copyfile(run / "dataset" / name, tmp / "dataset" / name)
    for name in ("policy.safetensors", "config.json", "state.json"):
        shutil.copyfile(best / name, tmp / "checkpoints" / "best" / name)
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--dest", type=Path, default=Path(__file__).resolve().parents[1] / "experts")
    a = ap.parse_args()
    print(ship(a.run, a.dest))


if __name__ == "__main__":
    main()
