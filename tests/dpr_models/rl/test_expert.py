"""An rl run as a collect-demos expert (`--expert rl:RUN`, or dapg: / rlpd:, the earlier prefixes): the state it
reads from a rendering env, the settings it constrains, the loaders that refuse what is no rl run, and collection
with it in the real simulator."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dpr_data.cli import main as dpr_data
from dpr_data.errors import ConfigError
from dpr_data.maniskill.collect import CollectDemosConfig, CollectFailed, collect_demos
from dpr_data.maniskill.experts.policy import check_compatible, load_expert
from dpr_models.rl.expert import StateExpert
from tests.conftest import REPO


def test_every_rl_prefix_loads_the_run_with_the_algorithm_its_config_names(dapg_run, tmp_path):
    expert = load_expert(dapg_run, "rl")
    assert isinstance(expert, StateExpert) and expert.algo == "dapg"
    assert (expert.task, expert.control_mode, expert.image_size, expert.cameras) == \
        ("PickCube-v1", "pd_ee_delta_pose", None, [])
    check_compatible(expert, "PickCube-v1", "pd_ee_delta_pose", 64, False, "default", "x")  # any images
    check_compatible(expert, "PickCube-v1", "pd_ee_delta_pose", 128, False, "minimal", "x", cameras=False)  # or none
    with pytest.raises(ConfigError, match="trained on PickCube-v1, not StackCube-v1"):
        check_compatible(expert, "StackCube-v1", "pd_ee_delta_pose", 128, False, "minimal", "x")
    with pytest.raises(ConfigError, match="--control-mode pd_ee_delta_pose"):
        check_compatible(expert, "PickCube-v1", "pd_joint_pos", 128, False, "minimal", "x")
    for prefix in ("dapg", "rlpd"):  # the earlier prefixes, whichever algorithm made the run
        old = load_expert(dapg_run, prefix)
        assert (old.checkpoint, old.algo, old.task, old.obs_dim) == (expert.checkpoint, "dapg", "PickCube-v1", 42)
    sac = tmp_path / "sac"
    shutil.copytree(dapg_run, sac, symlinks=True)
    cfg = (sac / "checkpoints" / "best").resolve() / "config.json"
    cfg.write_text(json.dumps({**json.loads(cfg.read_text()), "algo": "sac"}))
    assert load_expert(sac, "dapg").algo == "sac"  # no refusal of a "wrong" prefix: the config says what it is


def test_a_weak_expert_gets_the_attempts_its_measured_success_rate_needs(dapg_run, tmp_path):
    shipped = load_expert(REPO / "experts" / "PickCube-v1", "dapg")
    assert shipped.success_rate == json.loads((REPO / "experts" / "PickCube-v1" / "eval.json").read_text())["success_rate"]
    weak = tmp_path / "weak"
    shutil.copytree(dapg_run, weak, symlinks=True)
    state = (weak / "checkpoints" / "best").resolve() / "state.json"
    s = json.loads(state.read_text())
    s["best"] = dict(s["best"] or {}, iteration=s["iteration"], success_rate=0.2)  # as if evaluated at 20%
    state.write_text(json.dumps(s))
    assert load_expert(weak, "dapg").success_rate == 0.2
    cfg = CollectDemosConfig(task="PickCube-v1", out=tmp_path / "out", expert=f"dapg:{weak}", num_trajectories=1,
                             max_episode_steps=2, cameras=False, progress=False)
    caps = [cfg.attempts_cap(p) for p in (None, 0.0, 0.2, 1e-6, float("nan"), 96, -0.5, "0.5")]
    assert caps == [3, 3, 15, 100, 3, 3, 3, 3]  # 3 x N / p, at most 100 x N; a rate that is no rate: unknown
    with pytest.raises(CollectFailed, match="succeeded 0 times in 15 attempts"):
        collect_demos(cfg)  # 3 x N / p attempts, not 3 x N: the cap came from the run's own evaluation
    s["best"]["iteration"] = s["iteration"] - 1  # the rate of another checkpoint says nothing of this one
    state.write_text(json.dumps(s))
    assert load_expert(weak, "dapg").success_rate is None


def test_state_of_a_rendering_env_is_the_state_env_observation():
    from dpr_data.maniskill.rollout import ROBOT
    from dpr_data.maniskill.runtime import make_env
    from dpr_models.rl.envs import make_state_env, state_obs

    rgb = make_env("PickCube-v1", robot_uids=ROBOT, obs_mode="rgb", control_mode="pd_ee_delta_pose",
                   max_episode_steps=10, sensor_configs=dict(width=32, height=32))
    st = make_state_env("PickCube-v1", "pd_ee_delta_pose", 10)
    try:
        raw, _ = rgb.reset(seed=7, options={"reconfigure": True})
        ref, _ = st.reset(seed=7, options={"reconfigure": True})
        got = state_obs(rgb)
        assert got.shape == (1, 42) and "sensor_data" in raw and rgb.unwrapped.obs_mode == "rgb"
        np.testing.assert_allclose(got, ref.cpu().numpy(), atol=1e-5)
        a = np.full((1, 7), 0.3, np.float32)
        rgb.step(a)
        ref, *_ = st.step(a)
        np.testing.assert_allclose(state_obs(rgb), ref.cpu().numpy(), atol=1e-4)
    finally:
        rgb.close()
        st.close()


def test_collection_with_a_dapg_expert_records_attempts_and_bad_runs_are_one_line(dapg_run, tmp_path, capsys):
    cfg = CollectDemosConfig(task="PickCube-v1", out=tmp_path / "out", expert=f"dapg:{dapg_run}", num_trajectories=1,
                             max_attempts=2, max_episode_steps=3, image_size=32, progress=False)
    with pytest.raises(CollectFailed, match="succeeded 0 times in 2 attempts"):
        collect_demos(cfg)  # a barely trained expert: tried, recorded, nothing kept
    records = [json.loads(p.read_text()) for p in (tmp_path / "out" / "PickCube-v1" / ".staging").glob("attempt-*.json")]
    assert len(records) == 2 and not any(r["success"] for r in records)
    assert CollectDemosConfig(task="PickCube-v1", out=tmp_path, expert=f"dapg:{dapg_run}",
                              num_trajectories=5).attempts_cap() == 15  # 3 x N for a saved policy never evaluated
    broken = tmp_path / "broken"
    shutil.copytree(dapg_run, broken, symlinks=True)
    (broken / "checkpoints" / "best").resolve().joinpath("config.json").unlink()
    foreign = tmp_path / "foreign"
    shutil.copytree(dapg_run, foreign, symlinks=True)
    cfg = (foreign / "checkpoints" / "best").resolve() / "config.json"
    cfg.write_text(json.dumps({**json.loads(cfg.read_text()), "algo": "ddpg"}))
    for expert, msg in ((f"dapg:{broken}", "not an rl checkpoint"), (f"dapg:{tmp_path / 'none'}", "no rl checkpoint"),
                        (f"rl:{tmp_path / 'none'}", "no rl checkpoint"),
                        (f"rl:{foreign}", f"{cfg}: algo 'ddpg' is not one of dapg, ppo, rlpd, sac")):
        assert dpr_data(["collect-demos", "--task", "PickCube-v1", "--out", str(tmp_path / "o2"), "--expert", expert,
                         "--no-progress"]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    assert dpr_data(["collect-demos", "--task", "PickCube-v1", "--out", str(tmp_path / "o3"), "--expert", "ddpg:x"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "choose motion-planning or NAME:PATH with NAME one of dapg, policy, rl, rlpd" in err[0], err
