"""convert-demos on files written by ManiSkill 2 and 3 themselves, and on damaged copies."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds

from dpr_data.errors import SourceError
from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos
from dpr_data.shards.decode import decode_member
from dpr_data.shards.manifest import read_manifest
from dpr_data.shards.verify import verify
from tests.conftest import FIXTURES

MS2 = FIXTURES / "maniskill2" / "PickCube-v0.rgbd.pd_ee_delta_pose.h5"
MS3 = FIXTURES / "maniskill3" / "PickCube-v1.rgb.pd_ee_delta_pose.h5"
MS3_PLAN = FIXTURES / "maniskill3" / "PickCube-v1.motionplanning.h5"


def convert(file, out, **kw):
    if not Path(file).exists():
        pytest.skip(f"fixture missing: {file}")
    return convert_demos(ConvertDemosConfig(file=Path(file), out=Path(out), progress=False, **kw))


def samples(task_dir: Path):
    m = json.loads((task_dir / "manifest.json").read_text())
    urls = [str(task_dir / s["path"]) for rec in m["splits"].values() for s in rec["shards"]]
    return {s["__key__"]: s for s in wds.WebDataset(urls, shardshuffle=False)}


@pytest.mark.parametrize("fixture,cams,depth", [(MS2, ["base_camera", "hand_camera"], True), (MS3, ["base_camera"], False)])
def test_fixtures_convert_exactly(fixture, cams, depth, tmp_path):
    m = convert(fixture, tmp_path, depth=depth)
    task_dir = tmp_path / m.task
    assert verify(task_dir).ok
    assert m.cameras == cams
    groups = {g["name"]: slice(g["start"], g["stop"]) for g in m.proprio_groups}
    got = samples(task_dir)
    with h5py.File(fixture) as f:
        n_traj = len(f)
        for tid in range(n_traj):
            g = f[f"traj_{tid}"]
            T = len(g["actions"])
            layout = "image" if "image" in g["obs"] else "sensor_data"
            for t in (0, T // 2, T - 1):
                s = got[f"{tid:06d}/{t:04d}"]
                proprio = decode_member("npy", s["proprio.npy"])
                np.testing.assert_array_equal(proprio[groups["joint_pos"]], g["obs/agent/qpos"][t, :7])
                np.testing.assert_array_equal(proprio[groups["gripper_vel"]], g["obs/agent/qvel"][t, 7:])
                np.testing.assert_array_equal(proprio[groups["tcp_rot"]], g["obs/extra/tcp_pose"][t, 3:])
                np.testing.assert_allclose(proprio[groups["tcp_to_goal"]],
                                           g["obs/extra/goal_pos"][t] - g["obs/extra/tcp_pose"][t, :3], rtol=1e-6)
                np.testing.assert_array_equal(decode_member("npy", s["action.npy"]), g["actions"][t])
                for cam in cams:
                    np.testing.assert_array_equal(decode_member("png", s[f"{cam}.png"]), g[f"obs/{layout}/{cam}/rgb"][t])
                    if depth:
                        np.testing.assert_array_equal(decode_member("depth.png", s[f"{cam}.depth.png"]),
                                                      g[f"obs/{layout}/{cam}/depth"][t, ..., 0])
                meta = json.loads(s["json"])
                assert (meta["trajectory"], meta["step"], meta["success"]) == (tid, t, bool(g["success"][t]))
    index = pq.read_table(task_dir / "index.parquet").to_pylist()
    assert [r["trajectory"] for r in index] == list(range(n_traj))
    assert {r["split"] for r in index} == {"train", "val", "test"}  # 3 -> 1/1/1, 5 -> 3/1/1
    stats = json.loads((task_dir / "stats.json").read_text())
    train = [r for r in index if r["split"] == "train"]
    assert stats["num_samples"] == sum(r["length"] for r in train)
    assert set(stats["proprio"]) == set(groups) and len(stats["action"]["mean"]) == 7


def test_obsless_motion_planning_file_is_replayed_and_rendered(ms3_plan_demos):
    task_dir = ms3_plan_demos
    m = read_manifest(task_dir)
    assert verify(task_dir).ok and m.cameras == ["base_camera", "hand_camera"] and m.successes == 1
    got = samples(task_dir)
    first = got["000000/0000"]
    img = decode_member("png", first["hand_camera.png"])
    assert img.shape == (128, 128, 3) and img.std() > 10  # a real rendering, not a constant
    last = max(k for k in got if k.startswith("000000/"))
    assert json.loads(got[last]["json"])["success"] and json.loads(got[last]["json"])["done"]


def _copy(src: Path, dst_dir: Path) -> Path:
    if not src.exists():
        pytest.skip(f"fixture missing: {src}")
    dst = dst_dir / src.name
    shutil.copy(src, dst)
    shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def test_missing_keys_mismatched_lengths_and_nan_actions(tmp_path):
    for name, damage, message in [
        ("nokey", lambda f: f.__delitem__("traj_1/obs/agent/qvel"), "traj_1: observation has no 'qvel'"),
        ("short", lambda f: (f.__delitem__("traj_0/success"), f.create_dataset("traj_0/success", data=np.zeros(3, bool))),
         "traj_0: success has 3 steps, actions have 74"),
        ("nan", lambda f: f["traj_2/actions"].__setitem__((5, 0), np.nan), "traj_2: action at step 5 is not finite"),
        # every float array written is checked, not only the actions (a NaN observation made stats.json NaN)
        ("nanqpos", lambda f: f["traj_1/obs/agent/qpos"].__setitem__((4, 2), np.nan),
         r"traj_1: proprio joint_pos at step 4 is not finite \(nan in component 2\)"),
        ("infqvel", lambda f: f["traj_0/obs/agent/qvel"].__setitem__((0, 0), np.inf),
         r"traj_0: proprio joint_vel at step 0 is not finite \(inf"),
        ("nangoal", lambda f: f["traj_2/obs/extra/goal_pos"].__setitem__((7, 1), np.nan),
         "traj_2: goal at step 7 is not finite"),
    ]:
        d = tmp_path / name
        d.mkdir()
        p = _copy(MS3, d)
        with h5py.File(p, "r+") as f:
            damage(f)
        with pytest.raises(SourceError, match=message):
            convert(p, d / "out")
    (tmp_path / "nojson").mkdir()
    p = _copy(MS3, tmp_path / "nojson")
    p.with_suffix(".json").unlink()
    with pytest.raises(SourceError, match=r"\.json: missing"):
        convert(p, tmp_path / "nojson" / "out")


def _soft_body(dst: Path, task: str, target) -> Path:
    """The MS2 fixture reshaped into a ManiSkill 2 soft-body layout: `target` instead of goal_pos, one camera,
    and for the bucket tasks (Fill, Excavate) a 7-joint arm without gripper joints (so 6-D pd_ee_delta_pose actions)."""
    dst.mkdir(parents=True, exist_ok=True)
    p = dst / f"{task}.rgbd.pd_ee_delta_pose.h5"
    shutil.copy(MS2, p)
    js = json.loads(MS2.with_suffix(".json").read_text())
    js["env_info"]["env_id"] = task
    p.with_suffix(".json").write_text(json.dumps(js))
    with h5py.File(p, "r+") as f:
        for k in f:
            g = f[k]["obs"]
            g["extra/target"] = target(g["extra/goal_pos"][()])
            del g["extra/goal_pos"], g["image/hand_camera"]
            if task != "Hang-v0":
                for q in ("qpos", "qvel"):
                    v = g[f"agent/{q}"][()][:, :7]
                    del g[f"agent/{q}"]
                    g[f"agent/{q}"] = v
                a = f[k]["actions"][()][:, :6]
                del f[k]["actions"]
                f[k]["actions"] = a
    return p


@pytest.mark.parametrize("task,target,groups", [
    ("Fill-v0", lambda g: g[:, :2], {"goal_pos": 2, "tcp_to_goal": 2}),
    ("Hang-v0", lambda g: np.concatenate([g, np.tile([1.0, 0, 0, 0], (len(g), 1))], 1).astype(np.float32),
     {"goal_pos": 3, "tcp_to_goal": 3, "goal_rot": 4, "gripper_pos": 2}),
    ("Excavate-v0", lambda g: g[:, :1] * 0 + 250.0, {"target": 1}),
])
def test_soft_body_layouts_convert(task, target, groups, tmp_path):
    if not MS2.exists():
        pytest.skip(f"fixture missing: {MS2}")
    p = _soft_body(tmp_path / "src", task, target)
    m = convert(p, tmp_path / "out")
    assert m.task == task and m.cameras == ["base_camera"] and verify(tmp_path / "out" / task).ok
    widths = {g["name"]: g["stop"] - g["start"] for g in m.proprio_groups}
    assert {k: widths.get(k) for k in groups} == groups
    if task != "Hang-v0":
        assert "gripper_pos" not in widths and "gripper_vel" not in widths and widths["joint_pos"] == 7
    s = samples(tmp_path / "out" / task)["000000/0003"]
    with h5py.File(p) as f:
        want = f["traj_0/obs/extra/target"][3]
        tcp = f["traj_0/obs/extra/tcp_pose"][3, :3]
    np.testing.assert_allclose(decode_member("npy", s["goal.npy"]), np.ravel(want))
    if "tcp_to_goal" in groups:
        k = groups["tcp_to_goal"]
        sl = next(slice(g["start"], g["stop"]) for g in m.proprio_groups if g["name"] == "tcp_to_goal")
        np.testing.assert_allclose(decode_member("npy", s["proprio.npy"])[sl], np.ravel(want)[:k] - tcp[:k], rtol=1e-6)


def test_bad_input_never_touches_the_output(tmp_path, capsys):
    out = tmp_path / "out"
    convert(MS3, out)
    before = {p: p.read_bytes() for p in (out / "PickCube-v1").rglob("*") if p.is_file()}
    d = tmp_path / "bad"
    d.mkdir()
    p = _copy(MS3, d)
    with h5py.File(p, "r+") as f:
        a = f["traj_1/actions"][()]
        a[3, 0] = np.nan
        del f["traj_1/actions"]
        f["traj_1/actions"] = a
    # over good output without and with --overwrite, and into a new folder: the bad data is refused first (the
    # first as users run the command, the others through the same entry point in this process)
    from dpr_data.cli import main

    for i, (target, flags) in enumerate(((out, []), (out, ["--overwrite"]), (tmp_path / "fresh", ["--overwrite"]))):
        args = ["convert-demos", str(p), "--out", str(target), "--no-progress", *flags]
        if i == 0:
            r = subprocess.run([sys.executable, "-m", "dpr_data.cli", *args], capture_output=True, text=True)
            rc, err = r.returncode, r.stderr
        else:
            rc, err = main(args), capsys.readouterr().err
        line = err.strip().splitlines()[-1]
        assert rc == 1 and "Traceback" not in err and line.startswith("dpr-data: error: ")
        assert "traj_1: action at step 3 is not finite" in line
    assert {p: p.read_bytes() for p in (out / "PickCube-v1").rglob("*") if p.is_file()} == before
    assert not (tmp_path / "fresh").exists()
    js = json.loads(p.with_suffix(".json").read_text())
    del js["episodes"][0]["episode_id"]
    p.with_suffix(".json").write_text(json.dumps(js))
    with pytest.raises(SourceError, match=r"episodes\[0\] has no integer episode_id"):
        convert(p, tmp_path / "fresh")


def _edit_json(p: Path, edit) -> None:
    js = json.loads(p.with_suffix(".json").read_text())
    edit(js)
    p.with_suffix(".json").write_text(json.dumps(js))


def _swap_json(p: Path, other: Path) -> None:
    shutil.copy(other.with_suffix(".json"), p.with_suffix(".json"))


def _kw(js, **kw):
    js["env_info"]["env_kwargs"].update(kw)


@pytest.mark.parametrize("fixture,damage,message", [
    # the example: a ManiSkill 3 rgb file's h5 beside the motion-planning json it was replayed from
    (MS3, lambda p: _swap_json(p, MS3_PLAN), r"says obs_mode 'none', but .*traj_0 has observations"),
    (MS3_PLAN, lambda p: _swap_json(p, MS3), r"says obs_mode 'rgb', but .*traj_0 has no observations"),
    (MS3, lambda p: _edit_json(p, lambda js: (_kw(js, control_mode="pd_joint_pos"),
                                             [e.update(control_mode="pd_joint_pos") for e in js["episodes"]])),
     r"control mode pd_joint_pos, whose actions are 8-D for PickCube-v1's default robot, but .* has 7-D actions"),
    # a control mode of the same width (7-D): only a replay of the actions tells them apart
    (MS3, lambda p: _edit_json(p, lambda js: (_kw(js, control_mode="pd_ee_target_delta_pose"),
                                             [e.update(control_mode="pd_ee_target_delta_pose") for e in js["episodes"]])),
     r"says control mode pd_ee_target_delta_pose, but .*traj_0's actions replayed under it do not give its recorded "
     r"states \(.* off after step \d; is it another control mode of the same action width\?\)"),
    (MS2, lambda p: _edit_json(p, lambda js: _kw(js, control_mode="pd_ee_delta_pos")),
     r"control mode pd_ee_delta_pos, whose actions are 4-D for a 9-joint Panda, but .* has 7-D actions"),
    (MS3, lambda p: _edit_json(p, lambda js: js["episodes"][3].update(elapsed_steps=60)),
     r"says traj_3 has 60 steps, .* has \d+ actions"),
    (MS2, lambda p: _edit_json(p, lambda js: js["episodes"][1].update(elapsed_steps=81)),
     r"says traj_1 has 81 steps, .* has 80 actions"),
    (MS3, lambda p: _edit_json(p, lambda js: js["episodes"].pop()), r"lists 4 episodes, but .* also has traj_4"),
    (MS3, lambda p: _edit_json(p, lambda js: js["episodes"][1].update(episode_id=0)), r"lists episode 0 more than once"),
    (MS3, lambda p: _edit_json(p, lambda js: js["env_info"].update(env_id="StackCube-v1")),
     r"says env StackCube-v1 .*whose actors are \['cubeA', 'cubeB', 'table-workspace'\], but .* records"),
    (MS3_PLAN, lambda p: _edit_json(p, lambda js: js["env_info"].update(env_id="PushCube-v1")),
     r"says env PushCube-v1 .*whose actors are .* but .* records"),
    (MS3, lambda p: _edit_json(p, lambda js: _kw(js, robot_uids="panda_wristcam")),
     r"whose articulations are \['panda_wristcam'\], but .* records \['panda'\]"),
    # seeds exchanged between two episodes, or all shifted: each trajectory would convert under another's seed
    (MS3, lambda p: _edit_json(p, lambda js: (js["episodes"][0].update(episode_seed=1, reset_kwargs={"seed": 1}),
                                              js["episodes"][1].update(episode_seed=0, reset_kwargs={"seed": 0}))),
     r"says traj_0 starts from seed 1, but .*traj_0's first state \(.*\) is not what a reset from seed 1 gives"),
    (MS3_PLAN, lambda p: _edit_json(p, lambda js: [e.update(episode_seed=e["episode_seed"] + 100,
                                                           reset_kwargs={"seed": e["episode_seed"] + 100})
                                                  for e in js["episodes"]]),
     r"says traj_0 starts from seed 100, but"),
])
def test_a_json_that_does_not_describe_its_h5_is_refused(fixture, damage, message, tmp_path):
    """Everything the json claims that the h5 or the simulator can confirm is checked before OUT is touched."""
    p = _copy(fixture, tmp_path)
    damage(p)
    with pytest.raises(SourceError, match=message) as e:
        convert(p, tmp_path / "out")
    assert "\n" not in str(e.value) and str(p.with_suffix(".json")) in str(e.value)
    assert not (tmp_path / "out").exists()


def test_a_failed_overwrite_keeps_the_previous_demos_and_a_rerun_replaces_them(tmp_path, monkeypatch):
    import dpr_data.maniskill.convert as convert_module

    out = tmp_path / "out"
    convert(MS3, out, count=2)
    task = out / "PickCube-v1"
    def build_files():
        return {p.relative_to(task): p.read_bytes() for p in task.rglob("*")
                if p.is_file() and p.relative_to(task).parts[0] != ".overwrite"}

    before = build_files()

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(convert_module, "write_task_output", full_disk)
    with pytest.raises(OSError):
        convert(MS3, out, count=3, overwrite=True)
    assert build_files() == before
    monkeypatch.undo()
    m = convert(MS3, out, count=3, overwrite=True)
    assert m.trajectories == 3 and verify(task).ok and not (task / ".overwrite").exists()


def test_replay_options_on_a_file_with_observations_are_said_to_have_no_effect_and_not_recorded(tmp_path, caplog):
    """--image-size and --control-mode shape a replay only: on a file with its own observations they change nothing,
    so the manifest (and the card's rebuild command) keep their defaults and a rerun without them is up to date."""
    import logging

    with caplog.at_level(logging.WARNING):
        m = convert(MS3, tmp_path / "out", count=2, image_size=64, control_mode="pd_joint_pos")
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "--image-size 64 has no effect" in said and "--control-mode pd_joint_pos has no effect" in said
    assert m.config["image_size"] == 128 and m.config["control_mode"] == "pd_ee_delta_pose"
    assert m.model_extra["image_size"] != 64 and m.model_extra["control_mode"] == "pd_ee_delta_pose"
    again = convert(MS3, tmp_path / "out", count=2)  # the same build: not refused as "built with other options"
    assert again.config == m.config
