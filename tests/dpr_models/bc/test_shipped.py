"""The visual policy shipped in experts/PickCube-v1-bc/: its config is its recipe's command, it evaluates and acts
as collect-demos' expert in the real simulator, and it replays its recorded held-out episodes."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest
import tyro

from dpr_models.bc.config import MACHINE, BCConfig

REPO = Path(__file__).resolve().parents[3]
POLICY = REPO / "experts" / "PickCube-v1-bc"
RECIPE = POLICY / "recipe.sh"  # the commands that made it (the docs include this file)
pytestmark = pytest.mark.skipif(not (POLICY / "config.json").is_file(), reason=f"no shipped policy at {POLICY}")


def recipe_command() -> list[str]:
    lines = [ln for ln in RECIPE.read_text().splitlines() if ln.startswith("dpr-train bc ")]
    assert len(lines) == 1, f"{RECIPE} gives {len(lines)} bc commands for the shipped policy"
    return shlex.split(lines[0], comments=True)[2:]


def test_the_shipped_config_is_its_recipes_command_and_holds_no_machine_paths():
    saved = json.loads((POLICY / "config.json").read_text())
    cfg = tyro.cli(BCConfig, args=recipe_command())
    for key, value in cfg.to_json().items():
        if key in ("demos", *MACHINE):
            assert key not in saved or (key == "demos" and saved[key] == "dataset"), key
            continue
        assert saved[key] == value, f"{key} is {saved[key]!r} in config.json, {value!r} in {RECIPE.name}"
    text = (POLICY / "config.json").read_text() + (POLICY / "checkpoints" / "best" / "config.json").read_text()
    assert "/work/" not in text and "/home/" not in text and "/tmp/" not in text


def test_the_weights_are_half_precision_and_load_into_the_float32_policy():
    import torch
    from safetensors.torch import load_file

    from dpr_models.bc.evaluate import load_policy

    state = load_file(str(POLICY / "checkpoints" / "best" / "model.safetensors"))
    assert {v.dtype for v in state.values() if v.is_floating_point()} == {torch.float16}
    policy, cfg = load_policy(POLICY / "checkpoints" / "best")
    floats = [v for v in policy.state_dict().values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float32 for v in floats) and cfg["spec"]["in_channels"] == 3


def test_it_replays_its_recorded_held_out_episodes_ending_at_their_first_success():
    """A documented successful held-out episode (and a failed one) rolled out again, ending at the first success: the
    success recurs at about its recorded step, and an episode's length is its first success step or the horizon."""
    import torch

    from dpr_data.loaders import OnlineObservations
    from dpr_models.bc.evaluate import load_policy, run_episodes
    from dpr_models.devices import torch_threads

    recorded = json.loads((POLICY / "eval-heldout-seed1.json").read_text())
    eps = recorded["per_episode"]
    pick = [next(e for e in eps if e["success_once"])] + [e for e in eps if not e["success_once"]][:1]
    policy, _ = load_policy(POLICY / "checkpoints" / "best")
    obs = OnlineObservations(POLICY / "dataset")
    env = obs.make_env(recorded["max_episode_steps"])
    try:  # one thread, as the evaluation ran (one per env process); the test process keeps its own count after
        with torch_threads(1):
            got, _ = run_episodes(policy, obs, env, [e["seed"] for e in pick], torch.device("cpu"), end_at_success=True)
    finally:
        env.close()
    # The same machine gives the same episode per seed; another CPU's kernels (with AVX512-BF16 or without: oneDNN's
    # choice) round the policy's floats otherwise and the episode drifts: the recorded success must recur within a
    # few steps of where it was (measured on two machines: step 19 and 21); the failed one may go either way there.
    assert got[0]["success_once"], f"seed {pick[0]['seed']}: succeeded at step {pick[0]['first_success_step']} when recorded"
    assert abs(got[0]["first_success_step"] - pick[0]["first_success_step"]) <= 5, (got[0], pick[0])
    for have in got:
        assert have["steps"] == (have["first_success_step"] if have["success_once"] else recorded["max_episode_steps"])
        assert have["success_at_end"] is None


def test_collect_demos_with_the_shipped_policy_as_expert(tmp_path):
    from dpr_data.loaders import demo_trajectories
    from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos

    manifest = json.loads((POLICY / "dataset" / "manifest.json").read_text())
    m = collect_demos(CollectDemosConfig(task="PickCube-v1", out=tmp_path, expert=f"policy:{POLICY}", num_trajectories=1,
                                         image_size=manifest["image_size"], max_episode_steps=manifest["max_episode_steps"],
                                         max_attempts=10, progress=False))
    assert m.model_extra["trajectories"] == 1 and m.model_extra["expert"] == f"policy:{POLICY}"
    demos = demo_trajectories(tmp_path / "PickCube-v1", "train")
    assert all(t.success for t in demos.trajectories)
