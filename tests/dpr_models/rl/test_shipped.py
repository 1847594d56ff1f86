"""The experts shipped in experts/<task>/: their config is their recipe's command, and collect-demos with them
writes successful trajectories in the real simulator."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest
import tyro

from dpr_models.rl.config import RLConfig

REPO = Path(__file__).resolve().parents[3]
SHIPPED = sorted(p.parent for p in (REPO / "experts").glob("*/config.json")
                 if json.loads(p.read_text()).get("kind") == "dpr-rl-expert")  # the visual policies: tests/dpr_models/bc


def recipe_command(expert: Path) -> list[str]:
    """The training command in expert/recipe.sh, the commands that made it (the docs include that file)."""
    lines = [ln for ln in (expert / "recipe.sh").read_text().splitlines() if ln.startswith("dpr-train dapg ")]
    assert len(lines) == 1, f"{expert / 'recipe.sh'} gives {len(lines)} training commands"
    return shlex.split(lines[0], comments=True)[2:]


def test_the_rigid_task_experts_are_shipped():
    assert {REPO / "experts" / t for t in ("PickCube-v1", "StackCube-v1")} <= set(SHIPPED)


@pytest.mark.parametrize("expert", SHIPPED, ids=lambda p: p.name)
def test_shipped_config_is_its_recipes_command(expert):
    from dpr_models.rl.train import _comparable  # options newer than the expert: what it did (no demo resets)

    saved = _comparable(json.loads((expert / "config.json").read_text()))
    cfg = tyro.cli(RLConfig, args=recipe_command(expert))
    for key, value in _comparable(cfg.to_json()).items():
        if key in ("demos", "out", "progress", "resume"):
            continue
        if key == "control_mode" and value == "":
            continue  # '' is the demos' control mode, which config.json records resolved
        assert saved[key] == value, f"{expert.name}: {key} is {saved[key]!r} in config.json, {value!r} in recipe.sh"
    best = json.loads((expert / "checkpoints" / "best" / "state.json").read_text())["best"]
    assert (expert / "checkpoints" / "best" / "policy.safetensors").is_file() and best["success_rate"] > 0


# PickCube's expert in make test; the others (weaker and slower: more rendered attempts, longer ones) in make test-slow
COLLECTED = [pytest.param(p, marks=() if p.name == "PickCube-v1" else pytest.mark.slow, id=p.name) for p in SHIPPED]


@pytest.mark.parametrize("expert", COLLECTED)
def test_collect_with_the_shipped_expert_keeps_successful_trajectories(expert, tmp_path):
    from dpr_data.loaders import demo_trajectories
    from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
    from dpr_models.rl.expert import family as family_of

    family = family_of(json.loads((expert / "config.json").read_text())["algo"])
    horizon = json.loads((expert / "config.json").read_text())["max_episode_steps"]  # the expert's own
    m = collect_demos(CollectDemosConfig(task=expert.name, out=tmp_path, expert=f"{family}:{expert}", num_trajectories=3,
                                         image_size=32, max_episode_steps=horizon, progress=False))
    extra = m.model_extra
    assert extra["trajectories"] == 3 and extra["expert"] == f"{family}:{expert}" and extra["attempts"] >= 3
    assert extra["success_rate"] == 3 / extra["attempts"]
    demos = demo_trajectories(tmp_path / expert.name, "train")
    assert demos.control_mode == "pd_ee_delta_pose" and all(t.success for t in demos.trajectories)
    assert all(len(t.actions) < horizon for t in demos.trajectories)  # each ends at its first success
