"""pipelines/expert_stages.py on the shipped PickCube-v1 expert, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from tests.conftest import REPO

SCRIPT = REPO / "pipelines" / "expert_stages.py"
EXPERT = REPO / "experts" / "PickCube-v1"


def test_stage_flags_of_the_shipped_expert_on_held_out_seeds(tmp_path):
    if not (EXPERT / "config.json").is_file():
        pytest.skip(f"no shipped expert at {EXPERT}")
    out = tmp_path / "stages.json"
    r = subprocess.run([sys.executable, SCRIPT, EXPERT, "--episodes", "2", "--out", out], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    ever = res["ever_true"]
    assert res["task"] == "PickCube-v1" and res["episodes"] == 2 and len(set(res["seeds"])) == 2
    assert {"success", "is_grasped", "is_obj_placed", "is_robot_static"} <= set(ever)
    assert all(v in (0.0, 0.5, 1.0) for v in ever.values())
    # PickCube's success is the cube placed at the goal with the robot static: never without them
    assert ever["success"] <= min(ever["is_obj_placed"], ever["is_robot_static"])
    dataset_seeds = {r["seed"] for r in pq.read_table(EXPERT / "dataset" / "index.parquet").to_pylist()}
    assert not set(res["seeds"]) & dataset_seeds  # held out: no demo's seed
    assert "is_grasped" in r.stdout and "held-out episodes" in r.stdout


def test_a_folder_that_is_not_a_run_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, SCRIPT, tmp_path], capture_output=True, text=True)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(err) == 1 and str(tmp_path) in err[0] and "Traceback" not in r.stderr
