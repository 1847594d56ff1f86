"""The options of dpr-train rl (no simulator): the command under both its names, what a run's config.json
records, and what a --resume may change, for runs made before an option existed too."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import tyro

from dpr_models.rl.config import ALGOS, MACHINE, RLConfig, check_resume


def test_dapg_is_the_rl_command_under_its_earlier_name():
    from dpr_models.cli import Command

    args = ["--task", "StackCube-v1", "--demos", "d", "--out", "o", "--algo", "rlpd", "--demo-resets", "0.5"]
    rl, dapg = tyro.cli(Command, args=["rl", *args]), tyro.cli(Command, args=["dapg", *args])
    assert isinstance(rl, RLConfig) and rl == dapg and rl.algo == "rlpd"
    for algo in ALGOS:
        assert tyro.cli(Command, args=["rl", *args[:6], "--algo", algo]).algo == algo


def test_a_runs_config_leaves_out_where_and_how_it_ran():
    cfg = RLConfig(task="PickCube-v1", demos=Path("/data/demos"), out=Path("/runs/a"), progress=False, resume=True)
    saved = cfg.run_json()
    assert set(MACHINE) == {"out", "progress", "resume"} and not set(MACHINE) & set(saved)
    assert saved == {k: v for k, v in cfg.to_json().items() if k not in MACHINE} and saved["demos"] == "/data/demos"
    json.dumps(saved)  # as config.json holds it


@pytest.mark.parametrize("algo", ALGOS)
def test_a_run_whose_config_recorded_where_and_how_it_ran_resumes_from_anywhere(algo):
    """Runs made before config.json left MACHINE out recorded --out, --progress and --resume: they change nothing."""
    old = {**RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("/elsewhere/run"), algo=algo).to_json(),
           "progress": True, "resume": False}
    check_resume(old, RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("here"), algo=algo, progress=False,
                               resume=True).to_json(), Path("here"))
    with pytest.raises(ValueError, match="--seed 1 "):
        check_resume(old, RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("here"), algo=algo, seed=1).to_json(),
                     Path("here"))


def test_runs_made_before_an_option_existed_resume_only_with_what_they_did():
    def now(**kw):
        return RLConfig(task="StackCube-v1", demos=Path("d"), out=Path("o"), **kw).to_json()

    before_resets = {k: v for k, v in now().items() if not k.startswith(("demo_reset", "demo_horizon", "reverse_"))}
    check_resume(before_resets, now(), Path("o"))  # the demo-reset options' defaults change nothing without them
    with pytest.raises(ValueError, match="--demo-resets 0.5 "):
        check_resume(before_resets, now(demo_resets=0.5), Path("o"))
    before_limits = {k: v for k, v in now(demo_resets=0.5).items() if not k.startswith("demo_horizon")}
    with pytest.raises(ValueError, match="--demo-horizon-ratio 3.0 "):  # it ran to the task's horizon
        check_resume(before_limits, now(demo_resets=0.5), Path("o"))
    check_resume(before_limits, now(demo_resets=0.5, demo_horizon_ratio=0.0), Path("o"))
    before_k = {k: v for k, v in now(demo_resets=0.5).items() if k != "demo_reset_trajectories"}  # from every demo
    check_resume(before_k, now(demo_resets=0.5), Path("o"))
    with pytest.raises(ValueError, match="--demo-reset-trajectories 10 "):
        check_resume(before_k, now(demo_resets=0.5, demo_reset_trajectories=10), Path("o"))
    before_until = {k: v for k, v in now().items() if k != "demo_until"}  # its demos were cut at their success
    check_resume(before_until, now(), Path("o"))
    with pytest.raises(ValueError, match="--demo-until end "):
        check_resume(before_until, now(demo_until="end"), Path("o"))
    before_warmup = {k: v for k, v in now().items() if k != "value_warmup"}  # its policy moved from iteration 1
    check_resume(before_warmup, now(), Path("o"))
    with pytest.raises(ValueError, match="--value-warmup 2 "):
        check_resume(before_warmup, now(value_warmup=2), Path("o"))
    before_plr = {k: v for k, v in now().items() if k != "policy_lr"}  # its policy learned at --lr
    check_resume(before_plr, now(), Path("o"))
    with pytest.raises(ValueError, match="--policy-lr 3e-05 "):
        check_resume(before_plr, now(policy_lr=3e-5), Path("o"))
    # defaults are compared as what they resolve to: the same network and optimiser resume either way
    check_resume(now(), now(policy_activation="tanh", policy_lr=3e-4), Path("o"))
    check_resume(now(policy_activation="tanh", policy_lr=3e-4), now(), Path("o"))
    check_resume(now(algo="rlpd"), now(algo="rlpd", policy_activation="relu"), Path("o"))
    with pytest.raises(ValueError, match="--policy-activation relu "):  # auto is tanh for dapg
        check_resume(now(), now(policy_activation="relu"), Path("o"))
    with pytest.raises(ValueError, match="--policy-lr 0.0001 "):
        check_resume(now(), now(policy_lr=1e-4), Path("o"))
    with pytest.raises(ValueError) as e:  # what resolves apart only through another option is not named
        check_resume(now(), now(lr=1e-4, algo="rlpd"), Path("o"))
    assert "--lr 0.0001 " in str(e.value) and "--algo rlpd " in str(e.value)
    assert "policy" not in str(e.value)
