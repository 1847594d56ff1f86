"""The experts shipped in experts/<task>/: their config is their recipe's command, and collect-demos with them
writes successful trajectories in the real simulator."""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

import pytest
import tyro

from dpr_models.rl.config import MACHINE, RLConfig, comparable
from tests.conftest import script

REPO = Path(__file__).resolve().parents[3]
SHIPPED = sorted(p.parent for p in (REPO / "experts").glob("*/config.json")
                 if json.loads(p.read_text()).get("kind") == "dpr-rl-expert")  # the visual policies: tests/dpr_models/bc


def recipe_command(expert: Path) -> list[str]:
    """The training command in expert/recipe.sh, the commands that made it (the docs include that file): `dpr-train
    rl`, or `dapg`, its earlier name."""
    lines = [ln for ln in (expert / "recipe.sh").read_text().splitlines()
             if ln.startswith(("dpr-train rl ", "dpr-train dapg "))]
    assert len(lines) == 1, f"{expert / 'recipe.sh'} gives {len(lines)} training commands"
    return shlex.split(lines[0], comments=True)[2:]


def test_the_rigid_task_experts_are_shipped():
    assert {REPO / "experts" / t for t in ("PickCube-v1", "StackCube-v1")} <= set(SHIPPED)


@pytest.mark.parametrize("expert", SHIPPED, ids=lambda p: p.name)
def test_shipped_config_is_its_recipes_command_and_holds_no_machine_paths(expert):
    saved = comparable(json.loads((expert / "config.json").read_text()))  # options newer than the expert: what it did
    cfg = tyro.cli(RLConfig, args=recipe_command(expert))
    for key, value in comparable(cfg.to_json()).items():
        if key in ("demos", *MACHINE):
            assert key not in saved or (key == "demos" and saved[key] == "dataset"), key
            continue
        if key == "control_mode" and value == "":
            continue  # '' is the demos' control mode, which config.json records resolved
        assert saved[key] == value, f"{expert.name}: {key} is {saved[key]!r} in config.json, {value!r} in recipe.sh"
    best = json.loads((expert / "checkpoints" / "best" / "state.json").read_text())["best"]
    assert (expert / "checkpoints" / "best" / "policy.safetensors").is_file() and best["success_rate"] > 0
    for f in sorted(expert.rglob("*.json")):  # the configs, the evaluations, the dataset's metadata
        text = f.read_text()
        assert "/work/" not in text and "/home/" not in text and "/tmp/" not in text, f
    ckpt = json.loads((expert / "checkpoints" / "best" / "config.json").read_text())
    assert {k: v for k, v in ckpt.items() if k != "iteration"} == json.loads((expert / "config.json").read_text())


def test_a_reshipped_run_keeps_the_folders_recipe_and_names_no_machine_paths(dapg_run, tmp_path):
    """ship_expert.py on a new run (whose config.json already leaves MACHINE out) and on one made before it did:
    the configs name the demos as the dataset/ beside them, and a reship keeps the recipe.sh written by hand."""
    ship = script("pipelines/recipes/ship_expert.py").ship
    old = tmp_path / "old-run"
    shutil.copytree(dapg_run, old, symlinks=True)
    for f in (old / "config.json", (old / "checkpoints" / "best").resolve() / "config.json"):  # as runs wrote them
        f.write_text(json.dumps({**json.loads(f.read_text()), "out": str(old), "progress": True, "resume": False}))
    assert not {"out", "progress", "resume"} & set(json.loads((dapg_run / "config.json").read_text()))
    dest = tmp_path / "experts"
    (dest / "PickCube-v1").mkdir(parents=True)
    (dest / "PickCube-v1" / "recipe.sh").write_text("dpr-train rl --task PickCube-v1 ...\n")
    (dest / "PickCube-v1" / "stale.json").write_text("{}")
    for run in (dapg_run, old):
        out = ship(run, dest)
        assert out == dest / "PickCube-v1" and (out / "recipe.sh").read_text() == "dpr-train rl --task PickCube-v1 ...\n"
        assert not (out / "stale.json").exists()  # the rest is the run's
        for f in (out / "config.json", out / "checkpoints" / "best" / "config.json"):
            cfg = json.loads(f.read_text())
            assert cfg["demos"] == "dataset" and not set(MACHINE) & set(cfg) and str(tmp_path) not in f.read_text()
        from dpr_data.maniskill.experts.policy import load_expert

        expert = load_expert(out, "rl")
        assert (expert.task, expert.algo) == ("PickCube-v1", "dapg") and expert.success_rate is not None


# PickCube's expert in make test; the others (weaker and slower: more attempts, longer ones) in make test-slow
COLLECTED = [pytest.param(p, marks=() if p.name == "PickCube-v1" else pytest.mark.slow, id=p.name) for p in SHIPPED]


@pytest.mark.parametrize("expert", COLLECTED)
def test_collect_with_the_shipped_expert_keeps_successful_trajectories(expert, tmp_path):
    from dpr_data.loaders import demo_trajectories
    from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
    expert_name = f"rl:{expert}"  # whichever algorithm made it: its config.json says
    horizon = json.loads((expert / "config.json").read_text())["max_episode_steps"]  # the expert's own
    # state-only: the same physics as with cameras (tests/dpr_data/maniskill/test_collect.py); an rl expert in a
    # rendering collection: tests/dpr_models/rl/test_expert.py and `make demo`
    m = collect_demos(CollectDemosConfig(task=expert.name, out=tmp_path, expert=expert_name, num_trajectories=3,
                                         cameras=False, max_episode_steps=horizon, progress=False))
    extra = m.model_extra
    assert extra["trajectories"] == 3 and extra["expert"] == expert_name and extra["attempts"] >= 3
    assert extra["success_rate"] == 3 / extra["attempts"]
    demos = demo_trajectories(tmp_path / expert.name, "train")
    assert demos.control_mode == "pd_ee_delta_pose" and all(t.success for t in demos.trajectories)
    assert all(len(t.actions) < horizon for t in demos.trajectories)  # each ends at its first success
