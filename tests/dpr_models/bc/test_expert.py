"""A BC run as a collect-demos expert (`--expert policy:PATH`), through the dpr.experts entry point."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dpr_data.cli import main as dpr_data
from dpr_data.maniskill.collect import CollectDemosConfig, CollectFailed, collect_demos
from dpr_data.maniskill.experts.policy import load_expert, rollout
from dpr_models.bc.expert import BCExpert

from .conftest import SIZE


def test_entry_point_loads_the_run_and_rolls_it_out_in_the_recording_env(run, tmp_path):
    from dpr_data.maniskill.rollout import GOALS, ROBOT, StepRecorder
    from dpr_data.maniskill.runtime import make_env

    expert = load_expert(run)
    assert isinstance(expert, BCExpert) and expert.checkpoint.name == "00001"  # best
    assert (expert.control_mode, expert.image_size, expert.cameras, expert.depth) == \
        ("pd_ee_delta_pose", SIZE, ["base_camera"], False)
    from dpr_data.errors import ConfigError
    from dpr_data.maniskill.experts.policy import check_compatible

    check_compatible(expert, "PickCube-v1", "pd_ee_delta_pose", SIZE, False, "minimal", "x")
    for args, flag in ((("StackCube-v1", "pd_ee_delta_pose", SIZE, False, "minimal"), "trained on PickCube-v1"),
                       (("PickCube-v1", "pd_ee_delta_pose", SIZE, False, "default"), "--shader minimal"),
                       (("PickCube-v1", "pd_joint_pos", SIZE, False, "minimal"), "--control-mode pd_ee_delta_pose")):
        with pytest.raises(ConfigError, match=flag):
            check_compatible(expert, *args, "x")
    with pytest.raises(ConfigError, match="reads the base_camera views; drop --no-cameras"):
        check_compatible(expert, "PickCube-v1", "pd_ee_delta_pose", SIZE, False, "minimal", "x", cameras=False)
    env = make_env("PickCube-v1", robot_uids=ROBOT, obs_mode="rgb", control_mode=expert.control_mode,
                   max_episode_steps=10, sensor_configs=dict(width=SIZE, height=SIZE))
    rec = StepRecorder(env, GOALS.get("PickCube-v1"))
    try:
        traj = rollout(expert, rec, "PickCube-v1", 123, 4, False, "test")
        raw, _ = rec.reset(seed=123, options={"reconfigure": True})
        first = expert.act(raw, rec)
    finally:
        env.close()
    assert traj.actions.shape == (4, 7) and not traj.succeeded
    np.testing.assert_allclose(traj.actions[0], first, atol=1e-5)  # the recorded action is the policy's
    assert set(traj.images) == {"base_camera", "hand_camera"} and traj.images["base_camera"].shape == (4, SIZE, SIZE, 3)
    assert np.abs(np.diff(traj.proprio["joint_pos"], axis=0)).max() > 0  # the arm moved under the policy


def test_policy_expert_collection_records_its_attempts_and_moved_runs_still_load(run, tmp_path, capsys):
    cfg = CollectDemosConfig(task="PickCube-v1", out=tmp_path / "out", expert=f"policy:{run}", num_trajectories=1,
                             max_attempts=2, max_episode_steps=3, image_size=SIZE, progress=False)
    with pytest.raises(CollectFailed, match="succeeded 0 times in 2 attempts"):
        collect_demos(cfg)  # an untrained policy: every attempt is tried and recorded, none kept
    assert len(list((tmp_path / "out" / "PickCube-v1" / ".staging").glob("attempt-*.json"))) == 2
    # settings the policy was not trained with: one line naming the flag
    assert dpr_data(["collect-demos", "--task", "PickCube-v1", "--out", str(tmp_path / "o2"), "--expert",
                     f"policy:{run}", "--image-size", "128"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"pass --image-size {SIZE}" in err[0]
    # the run keeps its dataset's metadata: it still loads when its demos are gone
    moved = tmp_path / "moved"
    shutil.copytree(run, moved, symlinks=True)
    for cfg_file in moved.glob("checkpoints/*/config.json"):
        c = json.loads(cfg_file.read_text())
        cfg_file.write_text(json.dumps({**c, "demos": str(tmp_path / "gone")}))
    moved_expert = BCExpert(moved)
    assert moved_expert.obs.root == moved / "dataset" and moved_expert.obs.task == "PickCube-v1"
