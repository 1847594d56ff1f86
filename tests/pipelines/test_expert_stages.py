"""pipelines/diagnostics/expert_stages.py on the shipped PickCube-v1 expert, as a user runs it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from tests.conftest import REPO

SCRIPT = REPO / "pipelines" / "diagnostics" / "expert_stages.py"
EXPERT = REPO / "experts" / "PickCube-v1"


def stages(*args):
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True)


def test_stage_flags_of_the_shipped_expert_on_the_episodes_of_its_evaluation(tmp_path):
    if not (EXPERT / "eval.json").is_file():
        pytest.skip(f"no shipped expert at {EXPERT}")
    out = tmp_path / "stages.json"
    r = stages(EXPERT, "--episodes", "3", "--out", out)
    assert r.returncode == 0, r.stderr
    res, ev = json.loads(out.read_text()), json.loads((EXPERT / "eval.json").read_text())
    ever = res["ever_true"]
    # the held-out seeds `dpr-train eval` played (eval.json), the same episodes: its success rate on them
    assert res["task"] == "PickCube-v1" and res["seeds"] == ev["seeds"][:3]
    assert ever["success"] == pytest.approx(sum(e["success_once"] for e in ev["per_episode"][:3]) / 3)
    assert ever["success"] > 0 and {"is_grasped", "is_obj_placed", "is_robot_static"} <= set(ever)
    # PickCube's success is the cube placed at the goal with the robot static: never without them
    assert ever["success"] <= min(ever["is_obj_placed"], ever["is_robot_static"], ever["is_grasped"] + 1e-9)
    assert "is_grasped" in r.stdout and "3 held-out episodes" in r.stdout
    # --seeds train: the shipped expert's own demos' starts (its dataset's train split, in trajectory order)
    import pyarrow.parquet as pq

    r = stages(EXPERT, "--episodes", "2", "--seeds", "train", "--out", out)
    assert r.returncode == 0, r.stderr
    rows = sorted(pq.read_table(EXPERT / "dataset" / "index.parquet").to_pylist(), key=lambda r: r["trajectory"])
    res = json.loads(out.read_text())
    assert res["seeds"] == [r["seed"] for r in rows if r["split"] == "train"][:2] and res["seeds_from"] == "train"
    assert not set(res["seeds"]) & set(ev["seeds"]) and "2 train demos' seeds" in r.stdout


def test_bad_runs_are_one_line(tmp_path):
    if not (EXPERT / "config.json").is_file():
        pytest.skip(f"no shipped expert at {EXPERT}")
    copy = tmp_path / "expert"
    shutil.copytree(EXPERT, copy)
    shutil.rmtree(copy / "dataset")  # no held-out seeds beside it, and its config's --demos is another machine's
    ckpt_cfg = copy / "checkpoints" / "best" / "config.json"  # the config the policy is loaded with
    ckpt_cfg.write_text(json.dumps({**json.loads(ckpt_cfg.read_text()), "demos": str(tmp_path / "gone")}))
    for run in (tmp_path / "nothing", copy):
        r = stages(run)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 1 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "gone" in err[0]
