"""dpr-train rl (and dapg, its earlier name) on the real simulator: demo replay, the BC warm start, DAPG / RLPD
iterations on 2 CPU env processes, resume after a kill, evaluation of the run, and the bad input it refuses."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dpr_models.cli import main
from tests.conftest import killed_at

from .conftest import RUN, TINY, rows


def test_replayed_demos_are_real_states_of_successful_trajectories(dapg_run, ms3_demos):
    from dpr_data.loaders import demo_trajectories
    from dpr_models.rl.demos import DemoTransitions

    demos = DemoTransitions.load(dapg_run / "demos.safetensors")
    train = demo_trajectories(ms3_demos, "train")
    assert demos.replayed == len(train.trajectories) and demos.trajectories >= 1
    assert demos.obs.shape[1] == 42 and demos.actions.shape[1] == 7 and len(demos) <= train.steps
    # each replay ends at its success, and consecutive transitions chain (next_obs of one is obs of the next)
    assert int(demos.terminated.sum()) == demos.trajectories
    ends = set(torch.nonzero(demos.terminated).flatten().tolist())
    for i in range(len(demos) - 1):
        if i not in ends:
            torch.testing.assert_close(demos.next_obs[i], demos.obs[i + 1])
    assert float(demos.obs.std(0).max()) > 0.01  # the arm and the cube move


def test_dart_demos_replay_with_their_stepped_actions_and_keep_the_experts_labels(dart_pickcube, tmp_path):
    """A build with --action-noise replays with what its env stepped (every replay succeeds); the transitions' actions
    (the BC term's targets) are the expert's, the critic's (transitions("actions")) the stepped ones."""
    from dpr_data.loaders import demo_trajectories
    from dpr_models.rl.demos import DemoTransitions, replay_demos

    task_dir, _, _ = dart_pickcube
    d = replay_demos(task_dir, "PickCube-v1", "pd_ee_delta_pose", progress=False)
    d.save(tmp_path / "d.safetensors")
    d = DemoTransitions.load(tmp_path / "d.safetensors")
    train = demo_trajectories(task_dir, "train").trajectories
    assert d.trajectories == d.replayed == len(train) and d.stepped is not None
    first = np.append(d.first_steps(), len(d))
    labels = np.concatenate([t.actions[:b - a] for t, a, b in zip(train, first, first[1:])])
    stepped = np.concatenate([t.executed[:b - a] for t, a, b in zip(train, first, first[1:])])
    np.testing.assert_array_equal(d.actions.numpy(), np.clip(labels, -1, 1))
    np.testing.assert_array_equal(d.transitions("actions").numpy(), np.clip(stepped, -1, 1))
    assert np.abs(d.actions.numpy() - d.transitions("actions").numpy()).mean() > 0.01
    assert d.transitions("obs") is d.obs


def test_a_replay_worker_that_cannot_build_its_env_is_one_data_error(ms3_demos):
    """What only the simulator refuses (a control mode the Panda lacks) fails in each replay worker: one DataError
    naming the task and the mode, not a broken pool."""
    from dpr_data.loaders import DataError
    from dpr_models.rl.demos import replay_demos

    with pytest.raises(DataError, match="^PickCube-v1: .*pd_bogus"):
        replay_demos(ms3_demos, "PickCube-v1", "pd_bogus", progress=False, workers=2)


def test_demos_replayed_to_their_end_keep_the_experts_steps_after_success(dapg_run, ms3_demos, tmp_path):
    from dpr_data.loaders import demo_trajectories
    from dpr_models.rl.demos import DemoTransitions, replay_demos

    cut = DemoTransitions.load(dapg_run / "demos.safetensors")  # the default: each demo up to its first success
    whole = replay_demos(ms3_demos, "PickCube-v1", "pd_ee_delta_pose", progress=False, until="end")  # in-process
    whole.save(tmp_path / "d.safetensors")
    whole = DemoTransitions.load(tmp_path / "d.safetensors")
    train = demo_trajectories(ms3_demos, "train")
    assert whole.trajectories == cut.trajectories == len(train.trajectories)
    assert len(whole) == train.steps > len(cut)  # every recorded step, the planner's ones after success too
    a, b = whole.first_steps(), cut.first_steps()
    ends_a, ends_b = np.append(a[1:], len(whole)), np.append(b[1:], len(cut))
    import dataclasses

    np.testing.assert_array_equal(dataclasses.replace(cut, first=None).first_steps(), b)  # a cache made before `first`
    idx, starts = whole.start_steps(whole.trajectories)  # demo resets start up to each demo's first success only
    # the run replayed in its 2 worker processes, this replay in one: the same transitions, bit for bit
    for f in ("obs", "actions", "rewards", "next_obs", "states"):
        assert torch.equal(getattr(whole, f)[idx], getattr(cut, f)), f
    np.testing.assert_array_equal(starts, b)
    with pytest.raises(ValueError, match="--demo-until end, the run has success"):
        DemoTransitions.load(tmp_path / "d.safetensors", "success")
    for j, t in enumerate(train.trajectories):
        assert ends_a[j] - a[j] == len(t.actions)
        n = ends_b[j] - b[j]  # the cut replay is the start of the whole one, to the step of its first success
        torch.testing.assert_close(whole.obs[a[j]:a[j] + n], cut.obs[b[j]:ends_b[j]])
        assert whole.terminated[a[j] + n - 1] and not whole.terminated[a[j]:a[j] + n - 1].any()
        assert whole.terminated[ends_a[j] - 1]  # still a success at the demo's end


def test_warm_start_then_iterations_with_a_decaying_demo_term(dapg_run):
    r = rows(dapg_run)
    assert [int(x["iteration"]) for x in r] == [0, 1, 2]
    assert [int(x["env_steps"]) for x in r] == [0, 100, 200]
    assert r[0]["bc_loss"] != "" and r[0]["success_rate"] != ""  # the BC-only success rate, before any RL
    w = [float(x["demo_weight"]) for x in r]  # iteration 1 is the value warm-up: no demo term
    np.testing.assert_allclose(w, [0.1, 0.0, 0.1 * 0.95 ** 2], rtol=1e-6)
    assert float(r[1]["demo_loss"]) == 0 and float(r[1]["approx_kl"]) == 0 and float(r[1]["value_loss"]) > 0
    assert float(r[2]["demo_loss"]) != 0 and r[2]["pg_loss"] != ""
    assert all(x["success_rate"] != "" for x in r)
    cfg = json.loads((dapg_run / "config.json").read_text())
    assert (cfg["algo"], cfg["control_mode"], cfg["obs_dim"], cfg["act_dim"]) == ("dapg", "pd_ee_delta_pose", 42, 7)
    assert not {"out", "progress", "resume"} & set(cfg)  # where and how it ran: not what it computes
    # a gradient step changed the policy, and the normaliser moved with the rollouts
    ck = dapg_run / "checkpoints"
    first, warm, last = (load_file(str(ck / n / "policy.safetensors")) for n in ("000000", "000001", "last"))
    assert os.readlink(ck / "last") == "000002"
    assert all(torch.equal(first[k], warm[k]) for k in first if k.startswith("net.") or k == "log_std")  # frozen
    assert {"norm.mean", "norm.var", "log_std"} <= set(last)
    assert any(not torch.equal(first[k], last[k]) for k in first if k.startswith("net."))
    assert float(last["norm.count"]) > float(first["norm.count"])
    assert sorted(p.name for p in (dapg_run / "evals").iterdir()) == [f"iter-{k:06d}.json" for k in range(3)]


def test_eval_command_on_a_dapg_run_uses_held_out_seeds(dapg_run, ms3_demos, tmp_path):
    # --out: the shared run folder stays read-only (another worker may be copying it)
    assert main(["eval", "--policy", str(dapg_run), "--episodes", "3", "--max-episode-steps", "5", "--no-progress",
                 "--out", str(tmp_path / "eval.json")]) == 0
    res = json.loads((tmp_path / "eval.json").read_text())
    assert res["episodes"] == 3 and res["task"] == "PickCube-v1" and res["algo"] == "dapg"
    import pyarrow.parquet as pq

    demo_seeds = set(pq.read_table(ms3_demos / "index.parquet").column("seed").to_pylist())
    assert not demo_seeds & set(res["seeds"])
    assert all(e["steps"] <= 5 for e in res["per_episode"])


def test_rlpd_mixes_demos_and_resumes_its_replay(ms3_demos, tmp_path):
    out = tmp_path / "rlpd"
    args = ["rl", "--algo", "rlpd", "--task", "PickCube-v1", "--demos", str(ms3_demos), "--out", str(out),
            "--workers", "1", "--learning-starts", "50", "--critic-warmup", "10", "--batch-size", "32", *TINY]
    assert main([*args, "--total-env-steps", "200"]) == 0
    r = rows(out)
    assert [int(x["env_steps"]) for x in r] == [0, 100, 200]
    assert float(r[2]["critic_loss"]) > 0 and r[2]["actor_loss"] != "" and float(r[2]["alpha"]) > 0
    assert sorted(p.name for p in (out / "buffer").iterdir()) == ["000001.safetensors", "000002.safetensors"]
    assert main([*args, "--total-env-steps", "300", "--resume"]) == 0  # a longer budget is not a changed option
    assert [int(x["iteration"]) for x in rows(out)] == [0, 1, 2, 3]
    state = json.loads((out / "checkpoints" / "last" / "state.json").read_text())
    assert state["updates"] == int(round((300 - 50) * 0.5))  # updates continued from the saved count


def test_kill_mid_run_then_resume_matches_an_uninterrupted_run(ms3_demos, tmp_path):
    """...and the resume needs only the demos' manifest, stats and index (their shards are gone by then): a run
    carried to another machine resumes from its cached demos.safetensors."""
    import shutil

    demos = tmp_path / "demos" / ms3_demos.name
    shutil.copytree(ms3_demos, demos)
    common = ["--task", "PickCube-v1", "--demos", str(demos), "--workers", "2", "--total-env-steps", "400", *TINY]
    full = tmp_path / "full"
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:  # the trainer's learner runs on one thread; the caller gets its own count back
        assert main(["dapg", "--out", str(full), *common]) == 0
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "dpr_models.cli", "dapg", "--out", str(killed), *common]
    killed_at(cmd, "checkpoint:3")  # the trainer and its env processes, right after checkpoint 000002 (000000 first)
    last = killed / "checkpoints" / "last"
    assert last.is_symlink() and "000002" <= os.readlink(last) < "000004", "not killed mid-run"
    for split in ("train", "val", "test"):
        shutil.rmtree(demos / split, ignore_errors=True)
    assert main(["dapg", "--out", str(killed), *common, "--resume"]) == 0
    a, b = rows(full), rows(killed)
    assert [(x["iteration"], x["env_steps"]) for x in a] == [(x["iteration"], x["env_steps"]) for x in b]
    assert os.readlink(killed / "checkpoints" / "last") == os.readlink(full / "checkpoints" / "last") == "000004"
    # the resumed run continued the saved state: its normaliser has seen every step once, as the uninterrupted one
    counts = [float(load_file(str(r / "checkpoints" / "last" / "policy.safetensors"))["norm.count"]) for r in (full, killed)]
    assert counts[0] == pytest.approx(counts[1])


@pytest.mark.parametrize("extra, message", [
    (["--task", "StackCube-v1"], "demos of PickCube-v1, not --task StackCube-v1"),
    (["--control-mode", "pd_joint_delta_pos"], "recorded in pd_ee_delta_pose, not --control-mode pd_joint_delta_pos"),
    (["--sim-backend", "physx_cuda", "--device", "cpu"], "physx_cuda"),
])
def test_bad_input_is_one_line_and_creates_nothing(ms3_demos, tmp_path, capsys, extra, message):
    if "physx_cuda" in extra and torch.cuda.is_available():
        pytest.skip("a CUDA machine accepts physx_cuda")
    args = {"--task": "PickCube-v1", "--demos": str(ms3_demos), "--out": str(tmp_path / "run")}
    for i in range(0, len(extra), 2):
        args[extra[i]] = extra[i + 1]
    assert main(["dapg", *[x for kv in args.items() for x in kv], "--no-progress"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("extra, message", [
    (["--num-envs", "4"], "one env per process on physx_cpu"),
    (["--gamma", "1.5"], "--gamma must be in (0, 1]"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--demo-resets", "1.5"], "--demo-resets is a share of episodes, in [0, 1]"),
    (["--demo-resets", "0.5", "--algo", "ppo"], "--algo ppo learns from scratch"),
    (["--demo-resets", "0.5", "--sim-backend", "physx_cuda"], "not yet written for batched GPU envs"),
    (["--demo-reset-mode", "reverse"], "--demo-reset-mode reverse needs --demo-resets > 0"),
    (["--demo-reset-trajectories", "5"], "--demo-reset-trajectories needs --demo-resets > 0"),
    (["--demo-resets", "0.5", "--demo-reset-trajectories", "-1"], "--demo-reset-trajectories must be a finite number"),
    (["--demo-horizon-ratio", "inf"], "--demo-horizon-ratio must be a finite number >= 0"),
])
def test_bad_options_are_refused_while_parsing(ms3_demos, tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as e:  # tyro's one boxed message, exit 2
        main(["dapg", "--task", "PickCube-v1", "--demos", str(ms3_demos), "--out", str(tmp_path / "run"), *extra])
    assert e.value.code == 2
    assert message in " ".join(capsys.readouterr().err.split())
    assert not (tmp_path / "run").exists()


def test_wrong_kind_of_build_and_a_run_folder_in_use_are_refused(dapg_run, sample_source, tmp_path, capsys):
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    scannet = tmp_path / "scannet"
    build_scannet(BuildScanNetConfig(source=sample_source, out=scannet, progress=False))
    assert main(["dapg", "--task", "PickCube-v1", "--demos", str(scannet), "--out", str(tmp_path / "r")]) != 0
    assert "not ManiSkill demos" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    demos = json.loads((dapg_run / "config.json").read_text())["demos"]
    assert main(["dapg", "--task", "PickCube-v1", "--demos", demos, "--out", str(dapg_run)]) != 0
    assert "pass --resume" in capsys.readouterr().err
    assert main(["dapg", "--task", "PickCube-v1", "--demos", demos, "--out", str(dapg_run), "--resume", "--workers", "2",
                 "--total-env-steps", "200", *TINY, "--hidden", "64"]) != 0
    assert "changed options (--hidden 64 (the run has " in capsys.readouterr().err
    # a folder that is not a dapg run, and a dapg run killed before its first checkpoint (it starts over in place)
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"epochs": 3}))
    assert main(["dapg", "--task", "PickCube-v1", "--demos", demos, "--out", str(other), "--resume", "--no-progress"]) != 0
    assert "no checkpoint to resume from" in capsys.readouterr().err
    early = tmp_path / "early"
    early.mkdir()
    args = ["dapg", "--task", "PickCube-v1", "--demos", demos, "--out", str(early), "--workers", "1", *TINY,
            "--total-env-steps", "100"]
    (early / "config.json").write_text(json.dumps({**json.loads((dapg_run / "config.json").read_text()), "workers": 1,
                                                   "total_env_steps": 100, "keep_checkpoints": 1}))
    assert main([*args, "--resume"]) == 0
    assert [int(r["iteration"]) for r in rows(early)] == [0, 1]


def test_non_finite_weights_stop_the_run_with_the_last_checkpoint_intact(ms3_demos, tmp_path, capsys):
    from safetensors.torch import save_file

    out = tmp_path / "nan"
    common = ["dapg", "--task", "PickCube-v1", "--demos", str(ms3_demos), "--out", str(out), "--workers", "1", *TINY]
    assert main([*common, "--total-env-steps", "100"]) == 0
    before = (out / "checkpoints" / "last").resolve()
    # a value network gone NaN (as a diverging run's would): the next update poisons the policy
    t = load_file(str(before / "training.safetensors"))
    key = next(k for k in t if k.startswith("value.") and k.endswith("bias"))
    t[key] = torch.full_like(t[key], float("nan"))
    save_file(t, str(before / "training.safetensors"))
    snapshot = {p.name: p.read_bytes() for p in before.iterdir()}
    assert main([*common, "--total-env-steps", "200", "--resume"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "iteration 2" in err[0] and "non-finite" in err[0] and "intact" in err[0], err
    assert (out / "checkpoints" / "last").resolve() == before
    assert {p.name: p.read_bytes() for p in before.iterdir()} == snapshot
    assert [int(r["iteration"]) for r in rows(out)] == [0, 1]


def test_resume_from_another_working_directory_and_refusing_other_demos(dapg_run, ms3_demos, tmp_path, monkeypatch,
                                                                        capsys):
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(dapg_run, copy, symlinks=True)
    before = rows(copy)
    monkeypatch.chdir(ms3_demos.parent)
    args = ["--task", "PickCube-v1", "--out", str(copy), *RUN, "--resume"]
    assert main(["dapg", "--demos", ms3_demos.name, *args]) == 0  # the same demos spelt relatively: already done
    assert rows(copy) == before
    other = tmp_path / "other"
    shutil.copytree(ms3_demos, other)
    assert main(["dapg", "--demos", str(other), *args]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--demos" in err[-1] and "the run has" in err[-1]


def test_demo_resets_put_the_scene_in_a_demo_state(dapg_run):
    """In one process: a reset moved to a demo transition's state shows that transition's observation, the scene
    really is there (its state observation matches; the rest of the demo's actions replay to success from it),
    the draw is deterministic per seed, and share 0 leaves the task's own reset alone."""
    from dpr_data.loaders import demo_info
    from dpr_models.rl.demos import DemoTransitions
    from dpr_models.rl.envs import ROBOT, DemoStarts, _CpuFactory, state_obs

    demos = DemoTransitions.load(dapg_run / "demos.safetensors")
    assert demos.states is not None and demos.states.shape[0] == len(demos) and torch.isfinite(demos.states).all()
    mode = demo_info(dapg_run / "dataset", "train").control_mode
    starts = DemoStarts(demos.states.numpy(), demos.obs.numpy(), demos.first_steps(), 1.0)
    env, plain = (_CpuFactory("PickCube-v1", mode, 200, ROBOT, s)() for s in (starts, None))
    try:
        obs, _ = env.reset(seed=11)
        (i,) = np.flatnonzero((demos.obs.numpy() == obs).all(1))[:1]
        here = state_obs(env.unwrapped)[0]
        assert np.isclose(here, obs, atol=1e-5).sum() >= len(obs) - 1  # all but the contact flag, before a step
        torch.testing.assert_close(env.unwrapped.get_state()[0], demos.states[i])
        end = int(np.flatnonzero(demos.terminated.numpy()[i:])[0]) + i
        for a in demos.actions[i:end + 1].numpy():
            _, _, term, _, info = env.step(a)
        assert term and info["success"]
        again, _ = env.reset(seed=11)
        np.testing.assert_array_equal(again, obs)
        assert not (demos.obs.numpy() == plain.reset(seed=11)[0]).all(1).any()  # the task's own initial state
        env.starts = DemoStarts(starts.states, starts.obs, starts.first, 1.0, horizon_ratio=1.0, horizon_min=10)
        env.reset(seed=11)  # the same start, cut after max(10, the steps its demo took from there)
        j = int(np.searchsorted(starts.first, i, side="right") - 1)
        limit = max(10, int(starts.lengths[j] - (i - starts.first[j])))  # horizon_min=10
        for t in range(1, 200):
            _, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape, np.float32))
            if term or trunc:
                break
        assert term or (trunc and t == limit)
        env.starts = DemoStarts(starts.states, starts.obs, starts.first, 0.0)
        np.testing.assert_allclose(env.reset(seed=11)[0], plain.reset(seed=11)[0], atol=1e-6)
    finally:
        env.close()
        plain.close()
    from dpr_data.loaders import DataError

    with pytest.raises(DataError, match="the demos' simulator states are 69-D, PickCube-v1's 70-D"):
        _CpuFactory("PickCube-v1", mode, 200, ROBOT, DemoStarts(starts.states[:, 1:], starts.obs, starts.first, 1.0))()


def test_demo_resets_reach_the_env_processes_and_their_autoresets(dapg_run):
    """Through the env processes: uniform starts, then the reverse curriculum's starts, which move when the
    training process moves them; every step says where its episodes began."""
    from dpr_data.loaders import demo_info
    from dpr_models.rl.demos import DemoTransitions
    from dpr_models.rl.envs import DemoStarts, make_envs

    demos = DemoTransitions.load(dapg_run / "demos.safetensors")
    mode = demo_info(dapg_run / "dataset", "train").control_mode
    first = demos.first_steps()
    known = demos.obs.numpy()
    for reverse in (False, True):
        starts = DemoStarts(demos.states.numpy(), known, first, 1.0, reverse=reverse)
        envs = make_envs("PickCube-v1", mode, 3, 2, "physx_cpu", torch.device("cpu"), starts=starts)
        try:
            obs = envs.reset([1, 2]).numpy()
            began = envs.origins
            for o, (j, step) in zip(obs, began):
                np.testing.assert_array_equal(o, known[first[j] + step])  # the state it says it began at
                if reverse:
                    assert step == starts.lengths[j] - 1  # the curriculum's first start: the demo's last step
            if reverse:
                envs.set_demo_pointers(np.zeros(len(first), np.int64))  # every start moved to the demo's first step
            ended = 0
            for _ in range(3):  # horizon 3: each env ends (at its success or the horizon) and resets itself
                st = envs.step(torch.zeros(2, envs.act_dim))
                now = envs.origins
                for i in np.flatnonzero((st.terminated | st.truncated).numpy()):
                    ended += 1
                    np.testing.assert_array_equal(st.origin[i], began[i])  # the ended episode's origin
                    j, step = now[i]
                    np.testing.assert_array_equal(st.obs[i].numpy(), known[first[j] + step])  # the new one's
                    assert step == 0 or not reverse
                began = now
            assert ended >= 2
        finally:
            envs.close()


def test_a_reverse_curriculum_run_reports_demo_started_episodes_and_keeps_its_state(ms3_demos, tmp_path, capsys):
    out = tmp_path / "rc"
    args = ["dapg", "--task", "PickCube-v1", "--demos", str(ms3_demos), "--out", str(out), "--workers", "2",
            "--demo-resets", "0.5", "--demo-reset-mode", "reverse", "--eval-every", "0", *TINY]
    assert main([*args, "--total-env-steps", "100", "--demo-reset-trajectories", "99"]) == 1
    assert "--demo-reset-trajectories 99: only 3 of the 3 train demos" in capsys.readouterr().err
    replayed = (out / "demos.safetensors").stat().st_mtime_ns
    # a start that failed after its replay resumes in place, with other options than the replay's, and its demos
    args = [*args, "--demo-reset-trajectories", "2"]  # the curriculum over the first two train demos only
    assert main([*args, "--total-env-steps", "100", "--resume"]) == 0
    assert (out / "demos.safetensors").stat().st_mtime_ns == replayed
    state = (out / "checkpoints" / "last").resolve() / "state.json"
    st = json.loads(state.read_text())
    assert len(st["curriculum"]["recent"]) == len(st["curriculum"]["pointers"])
    st["curriculum"]["pointers"] = [0] * len(st["curriculum"]["pointers"])  # as if every start had moved to the first
    state.write_text(json.dumps(st))
    assert main([*args, "--total-env-steps", "200", "--resume"]) == 0
    r = rows(out)
    assert [int(x["iteration"]) for x in r] == [0, 1, 2]
    assert int(r[1]["demo_episodes"]) >= 1 and float(r[1]["curriculum_remaining"]) > 0.9  # starts at the demos' ends
    assert float(r[2]["curriculum_remaining"]) == 0.0  # the resumed run went on from the saved curriculum
    st = json.loads((out / "checkpoints" / "last" / "state.json").read_text())
    from dpr_models.rl.demos import DemoTransitions

    demos = DemoTransitions.load(out / "demos.safetensors")
    lengths = np.diff(np.append(demos.first_steps(), len(demos)))[:2]
    assert demos.trajectories > 2 and len(st["curriculum"]["pointers"]) == len(lengths)
    assert all(0 <= p <= n - 1 for p, n in zip(st["curriculum"]["pointers"], lengths))

