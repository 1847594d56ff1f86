"""dpr-train bc and dpr-train eval on demos converted from ManiSkill's own file, in the real simulator."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys

import pytest
from safetensors.torch import load_file

from dpr_data.errors import DprDataError
from dpr_data.loaders import OnlineObservations
from dpr_models.bc.config import EvalOptions
from dpr_models.bc.evaluate import evaluate_checkpoint
from dpr_models.cli import main

from .conftest import FAST


def test_run_writes_metrics_evaluation_and_keeps_only_last_and_best(run):
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,step,train_loss,val_loss") and len(rows) == 3
    assert float(rows[2].split(",")[3]) > 0  # a val loss from the val split
    ev = json.loads((run / "eval.json").read_text())
    assert ev["episodes"] == 2 and ev["success_rate_metric"] == "success_once" and ev["epoch"] == 1
    assert {e["steps"] for e in ev["per_episode"]} == {4}
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert ckpts == ["00001", "best", "last"]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["spec"]["in_channels"] == 3 and cfg["spec"]["action_dim"] == 7 and cfg["policy"]["proprio"] == "inject"


def test_eval_uses_real_episodes_on_seeds_disjoint_from_the_demos_and_any_worker_count(run, demos, tmp_path):
    opts = dict(episodes=2, max_episode_steps=6, save_videos=1, video_format="gif")
    one = evaluate_checkpoint(run / "checkpoints" / "last", demos, EvalOptions(**opts), "cpu", tmp_path / "v1", False)
    two = evaluate_checkpoint(run / "checkpoints" / "last", demos, EvalOptions(workers=2, **opts), "cpu", tmp_path / "v2",
                              False)
    train_seeds = OnlineObservations(demos).dataset_seeds
    assert len(train_seeds) == 5 and not set(one["seeds"]) & train_seeds
    assert one["per_episode"] == two["per_episode"]  # deterministic per seed, whatever the number of processes
    assert all(e["return"] != 0 for e in one["per_episode"])  # the env's dense reward reached us
    import imageio.v3 as iio

    frames = iio.imread(one["videos"][0], index=None)
    assert frames.shape[0] == 6 and frames.shape[1:3] == (64, 64)  # one camera, the demos' 64 px, one frame per step


def test_cli_eval_writes_eval_json(run, tmp_path):
    out = tmp_path / "e.json"
    assert main(["eval", "--policy", str(run), "--episodes", "1", "--max-episode-steps", "3", "--no-progress",
                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["episodes"] == 1 and len(res["seeds"]) == 1 and res["checkpoint"].endswith("00001")


def test_killed_run_resumes_to_the_same_weights(run, demos, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "dpr_models.cli", "bc", "--demos", str(demos), "--out", str(out), *FAST,
           "--eval-every", "0"]
    # killed right after its first epoch (00000 of 2) is committed (dpr_data/faults.py), then resumed
    assert subprocess.run(cmd, env={**os.environ, "DPR_FAULT": "checkpoint:1"}, capture_output=True,
                          timeout=600).returncode == -signal.SIGKILL
    assert os.readlink(out / "checkpoints" / "last") == "00000"
    assert main(["bc", "--demos", str(demos), "--out", str(out), *FAST, "--eval-every", "0", "--resume"]) == 0
    # the first run's weights after its 2 epochs (it evaluated, which draws no training randomness)
    a = load_file(str(run / "checkpoints" / "last" / "model.safetensors"))
    b = load_file(str(out / "checkpoints" / "last" / "model.safetensors"))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert len((out / "metrics.csv").read_text().splitlines()) >= 3


def test_bad_input_is_one_line(demos, tmp_path, capsys):
    assert main(["bc", "--demos", str(tmp_path / "none"), "--out", str(tmp_path / "r"), *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none" in err[0] and "Traceback" not in err[0]
    assert main(["bc", "--demos", str(demos), "--out", str(tmp_path / "r"), *FAST, "--rgbd"]) == 1
    assert "without depth" in capsys.readouterr().err
    assert main(["eval", "--policy", str(tmp_path / "nothing")]) == 1
    assert "no bc checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("mode,width", [("pd_joint_pos", 8), ("pd_ee_delta_pos", 4)])
def test_eval_refuses_a_policy_whose_action_size_is_not_the_envs(run, demos, mode, width, tmp_path, capsys):
    """Demos that claim another control mode: the env takes other actions than the policy makes, said up front."""
    other = tmp_path / "demos"
    shutil.copytree(demos, other)
    m = json.loads((other / "manifest.json").read_text())
    m["control_mode"] = mode
    (other / "manifest.json").write_text(json.dumps(m))
    says = f"not demos this policy can act on (control_mode '{mode}', the policy's 'pd_ee_delta_pose'"
    with pytest.raises(DprDataError, match=re.escape(says)):
        evaluate_checkpoint(run / "checkpoints" / "last", other, EvalOptions(episodes=1, max_episode_steps=2), "cpu",
                            None, False)
    assert main(["eval", "--policy", str(run), "--demos", str(other), "--episodes", "1", "--no-progress",
                 "--out", str(tmp_path / "e.json")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and not (tmp_path / "e.json").exists()
    # the action width is checked against the env itself too, where a manifest cannot tell (a width it misstates)
    from dpr_models.bc.evaluate import load_policy, run_episodes

    policy, _ = load_policy(run / "checkpoints" / "last")
    obs = OnlineObservations(other)
    env = obs.make_env(2)
    try:
        with pytest.raises(DprDataError, match=f"the policy outputs 7-D actions, but the env takes {width}-D actions"):
            run_episodes(policy, obs, env, [0], "cpu")
    finally:
        env.close()


@pytest.mark.parametrize("field,value", [("task", "PushCube-v1"), ("cameras", ["hand_camera"]),
                                         ("proprio_groups", [{"name": "joint_pos", "start": 0, "stop": 9}])])
def test_eval_refuses_demos_of_another_task_or_observation_layout(run, demos, tmp_path, field, value):
    other = tmp_path / "demos"
    shutil.copytree(demos, other)
    m = json.loads((other / "manifest.json").read_text())
    m[field] = value
    (other / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DprDataError, match=re.escape(f"not demos this policy can act on ({field} ")):
        evaluate_checkpoint(run / "checkpoints" / "last", other, EvalOptions(episodes=1, max_episode_steps=2), "cpu",
                            None, False)


def test_eval_on_its_own_demos_path_rebuilt_since_training_is_refused(demos, tmp_path):
    """The same --demos path, rebuilt with other cameras after training: compared with the manifest the run kept."""
    shutil.copytree(demos, tmp_path / "demos")
    assert main(["bc", "--demos", str(tmp_path / "demos"), "--out", str(tmp_path / "r"), *FAST, "--eval-every", "0",
                 "--epochs", "1"]) == 0
    m = json.loads((tmp_path / "demos" / "manifest.json").read_text())
    m["cameras"] = ["hand_camera"]
    (tmp_path / "demos" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DprDataError, match=re.escape("not demos this policy can act on (cameras ")):
        evaluate_checkpoint(tmp_path / "r" / "checkpoints" / "last", tmp_path / "demos",
                            EvalOptions(episodes=1, max_episode_steps=2), "cpu", None, False)


def test_resume_over_demos_rebuilt_under_the_run_is_refused(demos, tmp_path, capsys):
    shutil.copytree(demos, tmp_path / "demos")
    args = ["bc", "--demos", str(tmp_path / "demos"), "--out", str(tmp_path / "r"), *FAST, "--eval-every", "0"]
    assert main([*args, "--epochs", "1"]) == 0
    m = json.loads((tmp_path / "demos" / "manifest.json").read_text())
    m["splits"]["train"]["shards"][0]["sha256"] = "0" * 64  # as a rebuild with other content would record
    (tmp_path / "demos" / "manifest.json").write_text(json.dumps(m))
    capsys.readouterr()
    assert main([*args, "--epochs", "1", "--resume"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume over other data" in err[0] and "1 of its shards changed" in err[0], err


def test_resume_from_another_working_directory_and_refusing_other_demos(run, demos, tmp_path, monkeypatch, capsys):
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    monkeypatch.chdir(demos.parent)
    args = ["bc", "--out", str(copy), *FAST, "--eval-every", "2", "--episodes", "2", "--max-episode-steps", "4",
            "--resume"]
    assert main(["bc", "--demos", demos.name, *args[1:]]) == 0  # the same demos, spelt relatively: nothing to redo
    other = tmp_path / "other"
    shutil.copytree(demos, other)
    assert main(["bc", "--demos", str(other), *args[1:]]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--demos" in err[0] and "the run has" in err[0]


@pytest.mark.parametrize("workers", [1, 2])
def test_an_env_that_cannot_start_is_one_line_in_the_main_process_or_the_workers(run, demos, tmp_path, workers):
    """A regression guard over both paths (the simulator's refusal is already ours: runtime.make_env's ConfigError;
    a foreign error's one line is tested on worker_pool itself, tests/dpr_data/engines/test_local.py)."""
    bad = tmp_path / "demos"
    shutil.copytree(demos, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["control_mode"] = "pd_bogus"  # readable, but no env can be made in it: fails where the envs start
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DprDataError, match="pd_bogus") as e:
        evaluate_checkpoint(run / "checkpoints" / "last", bad, EvalOptions(episodes=2, max_episode_steps=2,
                                                                           workers=workers), "cpu", None, False)
    assert "\n" not in str(e.value)


def test_ending_episodes_at_their_first_success_keeps_success_once_per_seed(run, demos):
    """The paper's protocol: an episode that never succeeds runs the horizon either way; success_once is the same
    per seed, success_at_end is not measured (a succeeding policy's shorter episodes: tests/dpr_models/bc/test_shipped.py;
    a batch of GPU envs: pipelines/gpu_checks.sh)."""
    opts = dict(episodes=2, max_episode_steps=5)
    full = evaluate_checkpoint(run / "checkpoints" / "last", demos, EvalOptions(**opts), "cpu", None, False)
    ended = evaluate_checkpoint(run / "checkpoints" / "last", demos, EvalOptions(end_at_success=True, **opts), "cpu",
                                None, False)
    assert [e["success_once"] for e in full["per_episode"]] == [e["success_once"] for e in ended["per_episode"]]
    assert ended["success_at_end"] is None and "first success" in ended["episode_end"]
    assert full["episode_end"] == "horizon" and ended["max_episode_steps"] == full["max_episode_steps"] == 5
    for a, b in zip(full["per_episode"], ended["per_episode"]):
        assert b["success_at_end"] is None
        assert b["steps"] == (b["first_success_step"] if b["success_once"] else 5)
        if not a["success_once"]:
            assert a["return"] == b["return"]  # the same steps, so the same rewards


def test_train_seeds_are_the_train_demos_own_starts(run, demos):
    res = evaluate_checkpoint(run / "checkpoints" / "last", demos, EvalOptions(episodes=2, max_episode_steps=2,
                                                                              seeds="train"), "cpu", None, False)
    assert res["seed_set"] == "train" and res["seeds"] == OnlineObservations(demos).split_seeds("train")[:2]
    with pytest.raises(DprDataError, match="the train split has"):
        evaluate_checkpoint(run / "checkpoints" / "last", demos, EvalOptions(episodes=500, seeds="train"), "cpu",
                            None, False)


def test_options_a_run_cannot_honour_are_refused(run, capsys):
    """A dapg run's evaluation has neither option; GPU envs are seeded as a batch, so no demo's own scene."""
    expert = __import__("pathlib").Path(__file__).resolve().parents[3] / "experts" / "PickCube-v1"
    for flag in (["--end-at-success"], ["--seeds", "train"]):
        assert main(["eval", "--policy", str(expert), "--episodes", "1", "--no-progress", *flag]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "are for bc policies" in err[0]
    with pytest.raises(SystemExit) as e:
        main(["eval", "--policy", str(run), "--seeds", "train", "--sim-backend", "physx_cuda"])
    assert e.value.code == 2 and "physx_cpu" in capsys.readouterr().err


def test_a_loss_gone_non_finite_stops_the_run_in_one_line(demos, tmp_path, capsys):
    """A NaN that no build check saw (written into a shard afterwards, the file's size unchanged): training stops
    at the first non-finite loss, before the update, with one line and a non-zero exit."""
    import io

    import numpy as np

    from dpr_data.shards.writer import TarFileWriter, iter_tar_samples

    bad = tmp_path / "demos"
    shutil.copytree(demos, bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    rec = manifest["splits"]["train"]["shards"][0]
    samples = list(iter_tar_samples(bad / rec["path"]))
    w = TarFileWriter(bad / rec["path"])
    for i, (k, m) in enumerate(samples):
        if i == len(samples) // 2:
            buf = io.BytesIO()
            proprio = np.load(io.BytesIO(m["proprio.npy"]))
            np.save(buf, np.full_like(proprio, np.nan), allow_pickle=False)
            m = {**m, "proprio.npy": buf.getvalue()}
        w.add(k, m)
    w.close()
    rec["num_bytes"] = (bad / rec["path"]).stat().st_size
    (bad / "manifest.json").write_text(json.dumps(manifest))
    assert main(["bc", "--demos", str(bad), "--out", str(tmp_path / "r"), *FAST, "--eval-every", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "epoch 0, step" in err[0] and "the train loss became nan" in err[0], err
    assert "no checkpoint was saved" in err[0] and not (tmp_path / "r" / "checkpoints" / "last").exists()
