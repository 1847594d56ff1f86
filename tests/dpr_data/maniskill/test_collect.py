"""collect-demos with ManiSkill's motion planner in the real simulator (CPU physics, lavapipe rendering)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds

from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
from dpr_data.shards.decode import decode_member
from dpr_data.shards.verify import verify
from tests.conftest import ctrl_c, interruptible, tree_bytes


def task_samples(task_dir: Path) -> dict[str, dict]:
    m = json.loads((task_dir / "manifest.json").read_text())
    urls = [str(task_dir / s["path"]) for rec in m["splits"].values() for s in rec["shards"]]
    return {s["__key__"]: s for s in wds.WebDataset(urls, shardshuffle=False)}


def test_shards_decode_and_images_are_real(pickcube):
    task_dir, m = pickcube
    assert verify(task_dir).ok
    assert m.cameras == ["base_camera", "hand_camera"] and m.control_mode == "pd_ee_delta_pose"
    assert [g["name"] for g in m.proprio_groups][:8] == ["joint_pos", "gripper_pos", "joint_vel", "gripper_vel",
                                                          "tcp_pos", "tcp_rot", "goal_pos", "tcp_to_goal"]
    got = task_samples(task_dir)
    s = got["000000/0010"]
    for cam in m.cameras:
        img = decode_member("png", s[f"{cam}.png"])
        assert img.shape == (128, 128, 3) and img.std() > 10
    a = decode_member("npy", s["action.npy"])
    assert a.shape == (7,) and np.all(np.abs(a) <= 1)
    index = pq.read_table(task_dir / "index.parquet").to_pylist()
    assert [r["split"] for r in index].count("train") == 1 and len(index) == 3  # 3 -> 1/1/1
    assert all(r["success"] for r in index)


def test_each_trajectory_lies_whole_in_the_shards_of_its_split(pickcube):
    task_dir, m = pickcube
    index = {r["trajectory"]: r for r in pq.read_table(task_dir / "index.parquet").to_pylist()}
    where: dict[int, set[str]] = {}
    steps: dict[int, int] = {}
    for split, rec in json.loads((task_dir / "manifest.json").read_text())["splits"].items():
        urls = [str(task_dir / s["path"]) for s in rec["shards"]]
        for s in wds.WebDataset(urls, shardshuffle=False) if urls else []:
            t = int(s["__key__"].split("/")[0])
            where.setdefault(t, set()).add(split)
            steps[t] = steps.get(t, 0) + 1
    assert set(where) == set(index)
    for t, splits in where.items():  # read from the shards on disk, not from the split function
        assert splits == {index[t]["split"]} and steps[t] == index[t]["length"]


def test_recorded_actions_replayed_from_the_seed_succeed_and_proprio_equals_the_env(pickcube):
    """A fresh env, reset from the recorded seed, stepped with the actions read back from the shards."""
    from dpr_data.maniskill.rollout import ROBOT, to_numpy
    from dpr_data.maniskill.runtime import make_env

    task_dir, m = pickcube
    groups = {g["name"]: slice(g["start"], g["stop"]) for g in m.proprio_groups}
    got = task_samples(task_dir)
    env = make_env("PickCube-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", robot_uids=ROBOT,
                   max_episode_steps=m.max_episode_steps)
    for row in pq.read_table(task_dir / "index.parquet").to_pylist():
        tid = row["trajectory"]
        obs, _ = env.reset(seed=row["seed"], options={"reconfigure": True})  # as fresh as a new env
        for t in range(row["length"]):
            s = got[f"{tid:06d}/{t:04d}"]
            proprio = decode_member("npy", s["proprio.npy"])
            o = to_numpy(obs)
            agent, extra = o["agent"], o["extra"]
            expected = {
                "joint_pos": agent["qpos"][:7], "gripper_pos": agent["qpos"][7:], "joint_vel": agent["qvel"][:7],
                "gripper_vel": agent["qvel"][7:], "tcp_pos": extra["tcp_pose"][:3], "tcp_rot": extra["tcp_pose"][3:],
                "goal_pos": extra["goal_pos"], "tcp_to_goal": extra["goal_pos"] - extra["tcp_pose"][:3],
                "is_grasped": np.float32(extra["is_grasped"]).reshape(1),
            }
            assert set(expected) == set(groups)
            for name, want in expected.items():
                np.testing.assert_array_equal(proprio[groups[name]], want, err_msg=f"{name} at step {t}")
            obs, _, _, _, info = env.step(decode_member("npy", s["action.npy"]))
        assert bool(to_numpy(info["success"]))
    env.close()


def test_stack_cube_has_both_views_its_goal_and_depth_when_asked(tmp_path, monkeypatch):
    """One collection (they cost 30 s each): StackCube's two views and goal, and the depth members of --depth; its OUT
    on a store (memory://), so collect-demos' publish is tested too: the store holds the local build's files."""
    import uuid

    from dpr_data.loaders import bc_loader
    from dpr_data.shards.remote import RemoteOutput
    from tests.conftest import tree_bytes

    monkeypatch.setenv("DPR_WORK_DIR", str(tmp_path / "work"))
    out = f"memory://dpr-test-{uuid.uuid4().hex[:8]}/demos"
    m = collect_demos(CollectDemosConfig(task="StackCube-v1", out=out, num_trajectories=1, workers=1, depth=True,
                                         progress=False))
    task_dir = RemoteOutput(f"{out}/StackCube-v1").work  # the local copy the build was made in
    assert verify(f"{out}/StackCube-v1").ok and m.cameras == ["base_camera", "hand_camera"] and m.model_extra["depth"]
    import fsspec

    fs = fsspec.filesystem("memory")
    root = out[len("memory://"):] if out[len("memory://"):].startswith("/") else "/" + out[len("memory://"):]
    stored = {p[len(root) + len("/StackCube-v1/"):]: fs.cat_file(p) for p in fs.find(f"{root}/StackCube-v1")}
    assert stored == tree_bytes(task_dir)
    s = task_samples(task_dir)["000000/0000"]
    goal = decode_member("npy", s["goal.npy"])
    assert goal.shape == (3,) and 0.03 < goal[2] < 0.07  # on top of cube B, resting on the table
    s = task_samples(task_dir)["000000/0005"]
    for cam in m.cameras:
        d = decode_member(f"{cam}.depth.png", s[f"{cam}.depth.png"])
        assert d.dtype == np.uint16 and d.shape == (128, 128)
        assert 50 < np.median(d[d > 0]) < 5000 and d.std() > 10  # millimetres of a real scene, not a constant
    b = next(iter(bc_loader(task_dir, "train", batch_size=4, depth=True, normalize=False)))
    assert b["images"].shape[1] == 4  # RGB + depth channel for the rgbd variant


def test_no_cameras_writes_the_same_steps_without_images_and_bc_refuses_it(pickcube, tmp_path):
    """--no-cameras: a state-only build of the same attempts, whose actions, goals and proprioception are the
    camera build's exactly (the renderer changes nothing of the physics), plus the object state a state observation
    exposes; a BC loader names it in one line; its card says what it holds."""
    from dpr_data.errors import ConfigError, DprDataError
    from dpr_data.loaders import bc_loader, demo_trajectories
    from dpr_data.shards.inspect import summarize

    task_dir, m = pickcube
    s = collect_demos(CollectDemosConfig(task="PickCube-v1", out=str(tmp_path), num_trajectories=3, workers=1,
                                         cameras=False, progress=False))
    state_dir = tmp_path / "PickCube-v1"
    assert verify(state_dir).ok and s.cameras == [] and s.image_size is None and s.shader is None
    assert s.config["cameras"] is False and "cameras" not in m.config
    groups = {g["name"]: slice(g["start"], g["stop"]) for g in s.proprio_groups}
    assert m.proprio_groups == s.proprio_groups[:len(m.proprio_groups)] and "obj_pose" in groups
    with_cams, state = task_samples(task_dir), task_samples(state_dir)
    assert set(state) == set(with_cams) and len(state) > 30
    for key, got in state.items():
        assert not any(k.endswith("png") for k in got), key
        for member in ("action.npy", "goal.npy", "json"):
            assert got[member] == with_cams[key][member], (key, member)
        want = decode_member("npy", with_cams[key]["proprio.npy"])
        np.testing.assert_array_equal(decode_member("npy", got["proprio.npy"])[:len(want)], want, err_msg=key)
    assert [t.seed for t in demo_trajectories(state_dir).trajectories] == [t.seed for t in demo_trajectories(task_dir).trajectories]
    assert "no cameras (state only)" in summarize(state_dir)
    from dpr_data.cards.card import write_card
    from dpr_data.cards.check import check_card

    (state_dir / "samples.png").write_bytes(b"an earlier card's grid")
    text = write_card(state_dir).read_text()
    assert "tar shards, state only (no camera" in text and "no images" in text and "demo_trajectories(" in text
    assert "behavior-cloning" not in text.split("---")[1] and "renders" not in text  # its tags and caveats
    assert "![" not in text and not (state_dir / "samples.png").exists() and check_card(state_dir) == []
    from dpr_data.loaders import OnlineObservations

    seeds = OnlineObservations(state_dir, normalize=False).eval_seeds(5)  # a state expert's held-out seeds
    assert len(set(seeds)) == 5 and not set(seeds) & {t.seed for t in demo_trajectories(state_dir).trajectories}
    with pytest.raises(DprDataError, match="state-only demos build"):  # a BC policy's evaluation env: named
        OnlineObservations(state_dir).make_env()
    # a rerun resumes whatever the camera options (nothing rendered); with cameras it is another build
    again = collect_demos(CollectDemosConfig(task="PickCube-v1", out=str(tmp_path), num_trajectories=3, image_size=64,
                                             shader="default", cameras=False, progress=False))
    assert again.model_dump() == s.model_dump()
    from dpr_data.errors import OutputError

    with pytest.raises(OutputError, match=r"cameras: False -> \(not set\)"):
        collect_demos(CollectDemosConfig(task="PickCube-v1", out=str(tmp_path), num_trajectories=3, progress=False))
    with pytest.raises(DprDataError, match="state-only demos build"):
        bc_loader(state_dir, "train", batch_size=2)
    with pytest.raises(ConfigError, match="--depth needs the cameras"):
        CollectDemosConfig(task="PickCube-v1", out=str(tmp_path), depth=True, cameras=False)


def test_action_noise_steps_perturbed_actions_and_records_the_experts_corrections(dart_pickcube):
    """--action-noise (DART): the env steps the planner's action plus AR(1) noise on the arm's dims; action.npy keeps
    the planner's own action, which then corrects the drift the noise made; executed_action.npy replays the episode
    (the recorded proprioception, step by step, and the success); the build's identity and manifest name the noise."""
    from dpr_data.errors import ConfigError, OutputError
    from dpr_data.loaders import demo_trajectories
    from dpr_data.maniskill.rollout import ROBOT
    from dpr_data.maniskill.runtime import make_env

    task_dir, m, cfg = dart_pickcube
    assert verify(task_dir).ok and m.model_extra["action_noise"] == {"std": 0.05, "rho": 0.7}
    assert m.config["action_noise"] == 0.05 and m.config["action_noise_rho"] == 0.7
    got = task_samples(task_dir)
    env = make_env("PickCube-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", robot_uids=ROBOT,
                   max_episode_steps=m.max_episode_steps)
    joints = next(slice(g["start"], g["stop"]) for g in m.proprio_groups if g["name"] == "joint_pos")
    noise, correction = [], []
    for t in demo_trajectories(task_dir, "train").trajectories + demo_trajectories(task_dir, "val").trajectories + \
            demo_trajectories(task_dir, "test").trajectories:
        assert t.executed is not None and t.executed.shape == t.actions.shape
        diff = t.executed - t.actions
        assert np.abs(diff[:, :6]).mean() > 0.01 and (diff[:, 6] == 0).all()  # the arm's dims only, never the gripper
        env.reset(seed=t.seed, options={"reconfigure": True})
        for k, a in enumerate(t.stepped):
            s = got[f"{t.trajectory:06d}/{k:04d}"]
            want = decode_member("npy", s["proprio.npy"])
            qpos = env.unwrapped.agent.robot.get_qpos().numpy()[0]
            np.testing.assert_array_equal(want[joints], qpos[:7], err_msg=f"step {k}")  # the states it recorded
            _, _, _, _, info = env.step(a)
        assert bool(info["success"]) == t.success is True
        noise.append(diff[:-1, :3].ravel())  # the push the noise gave at step k ...
        correction.append((t.actions[1:, :3] - t.actions[:-1, :3]).ravel())  # ... and how the next label changed
    env.close()
    assert np.corrcoef(np.concatenate(noise), np.concatenate(correction))[0, 1] < -0.2  # the labels pull back
    with pytest.raises(OutputError, match="action_noise"):  # without noise: another build (the fixture's untouched)
        collect_demos(CollectDemosConfig(**cfg))
    assert verify(task_dir).ok
    for bad in (dict(action_noise=-0.1), dict(action_noise=2.0), dict(action_noise_rho=1.0), dict(action_noise_rho=0.5)):
        with pytest.raises(ConfigError, match="--action-noise"):
            CollectDemosConfig(**cfg, **bad)


@pytest.mark.slow  # 80 s; the same worker_pool's Ctrl-C is tested in make test by build-scannet's and engines/test_local.py
def test_ctrl_c_mid_collection_is_one_line_and_a_rerun_resumes_to_the_same_bytes(pickcube, tmp_path):
    """Ctrl-C while collecting with 2 workers: one line, every worker ended; resumed with 1 worker, the output is
    byte-identical to the uninterrupted run."""
    ref_dir, _ = pickcube
    cmd = [sys.executable, "-m", "dpr_data.cli", "collect-demos", "--task", "PickCube-v1", "--out", str(tmp_path),
           "--num-trajectories", "3", "--no-progress"]
    proc = interruptible(cmd + ["--workers", "2"], stdout=subprocess.DEVNULL)
    staging = tmp_path / "PickCube-v1" / ".staging"
    deadline = time.time() + 300
    while not list(staging.glob("attempt-*.json")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    rc, err, alive = ctrl_c(proc)
    assert rc == 130 and err == ["dpr-data: error: interrupted; rerun the same command to resume"] and not alive
    assert not json.loads((tmp_path / "PickCube-v1" / "manifest.json").read_text())["complete"]
    assert list(staging.glob("attempt-*.json")), "nothing was staged before the interrupt"
    subprocess.run(cmd + ["--workers", "1"], check=True, capture_output=True)
    assert tree_bytes(tmp_path / "PickCube-v1") == tree_bytes(ref_dir)


def test_missing_assets_and_unknown_task_are_one_line(tmp_path):
    env = {**os.environ, "DPR_DATA_DIR": str(tmp_path / "data")}
    env.pop("MS_ASSET_DIR", None)
    for task, message in [("PickSingleYCB-v1", "needs ManiSkill's 'ycb' assets"), ("NoSuchTask-v1", "unknown ManiSkill task")]:
        r = subprocess.run([sys.executable, "-m", "dpr_data.cli", "collect-demos", "--task", task, "--out",
                            str(tmp_path / "o")], capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        line = r.stderr.strip().splitlines()[-1]
        assert line.startswith("dpr-data: error: ") and message in line, line
    assert "python -m mani_skill.utils.download_asset ycb" in subprocess.run(
        [sys.executable, "-m", "dpr_data.cli", "collect-demos", "--task", "PickSingleYCB-v1", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, env=env).stderr


def test_a_worker_that_cannot_start_is_one_line(tmp_path):
    """An option only the simulator can refuse (here a control mode the Panda lacks) fails inside the env
    worker; its message reaches the user as one line, not as a broken process pool (a process of its own: the
    workers' stderr is the command's)."""
    r = subprocess.run([sys.executable, "-m", "dpr_data.cli", "collect-demos", "--task", "PickCube-v1",
                        "--num-trajectories", "1", "--control-mode", "pd_bogus", "--out", str(tmp_path / "o"),
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr and "BrokenProcessPool" not in r.stderr, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("dpr-data: error: PickCube-v1: ") and "pd_bogus" in line, line


def test_push_cube_gets_the_goal_its_camera_observations_lack(tmp_path):
    """PushCube's rgb observations have no goal_pos (ManiSkill gives it in state modes only): the demos record the
    target disc's centre, as its success test uses it, and the evaluator's first observation carries the same."""
    from dpr_data.loaders import OnlineObservations

    m = collect_demos(CollectDemosConfig(task="PushCube-v1", out=str(tmp_path), num_trajectories=1, workers=1,
                                         image_size=32, progress=False))
    assert m.model_extra["trajectories"] == 1
    s = task_samples(tmp_path / "PushCube-v1")["000000/0000"]
    goal = decode_member("npy", s["goal.npy"])
    assert goal.shape == (3,) and abs(goal[2]) < 0.01  # a disc lying on the table
    obs = OnlineObservations(tmp_path / "PushCube-v1")
    env = obs.make_env(5)
    try:
        raw, _ = env.reset(seed=int(json.loads(s["json"])["seed"]))
        _, _, first_goal, _ = obs.arrays(raw, env)
    finally:
        env.close()
    np.testing.assert_array_equal(first_goal[0], goal)
