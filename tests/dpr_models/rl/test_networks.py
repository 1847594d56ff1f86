"""The expert's networks: the activation option, saved and loaded with the checkpoint's config; PPO's value warm-up; the policy's learning rate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from dpr_models.rl import ppo
from dpr_models.rl.config import RLConfig
from dpr_models.rl.dapg import DAPG
from dpr_models.rl.demos import DemoTransitions
from dpr_models.rl.expert import load_state_policy
from dpr_models.rl.networks import GaussianPolicy
from dpr_models.rl.rlpd import RLPD


def _acts(policy: GaussianPolicy) -> set[type]:
    return {type(m) for m in policy.net if not isinstance(m, nn.Linear)}


@pytest.mark.parametrize("algo,option,want", [("dapg", "auto", "tanh"), ("rlpd", "auto", "relu"),
                                               ("dapg", "relu", "relu"), ("rlpd", "tanh", "tanh")])
def test_auto_is_tanh_for_ppo_and_relu_for_sac_and_an_explicit_choice_wins(algo, option, want):
    cfg = RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), algo=algo, policy_activation=option)
    assert cfg.activation == want
    policy = GaussianPolicy(10, 3, 16, squash=not cfg.on_policy, activation=cfg.activation)
    assert _acts(policy) == {nn.Tanh if want == "tanh" else nn.ReLU}


def test_a_checkpoint_loads_with_its_activation_and_an_old_one_with_the_default(tmp_path):
    torch.manual_seed(0)
    relu = GaussianPolicy(10, 3, 16, squash=False, activation="relu")
    obs = torch.randn(5, 10)
    for name, cfg, want in (("new", {"activation": "relu"}, nn.ReLU), ("old", {}, nn.Tanh)):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"obs_dim": 10, "act_dim": 3, "hidden": 16, "squash": False, **cfg}))
        save_file(relu.state_dict(), str(d / "policy.safetensors"))
        loaded, _ = load_state_policy(d)
        assert _acts(loaded) == {want}
        same = torch.allclose(loaded.act(obs), relu.act(obs))
        assert same == (want is nn.ReLU)  # the same weights through other layers act otherwise
    (tmp_path / "new" / "config.json").write_text(json.dumps({"obs_dim": 10, "act_dim": 3, "hidden": 16,
                                                              "squash": False, "activation": "gelu"}))
    with pytest.raises(ValueError, match="not an rl checkpoint .*activation 'gelu': choose one of tanh, relu"):
        load_state_policy(tmp_path / "new")


def _ppo_batch(policy: GaussianPolicy, value, T: int = 40, N: int = 2, D: int = 10) -> ppo.Batch:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(T, N, D, generator=g)
    with torch.no_grad():
        d = policy.dist(obs)
        a = d.sample()
        return ppo.Batch(obs=obs, actions=a, logp=d.log_prob(a).sum(-1), values=value(policy.norm(obs)),
                         rewards=torch.randn(T, N, generator=g), dones=(torch.rand(T, N, generator=g) < 0.1).float(),
                         next_value=torch.zeros(N))


@pytest.mark.parametrize("frozen", [True, False])
def test_a_value_warmup_update_moves_the_value_alone(frozen):
    torch.manual_seed(0)
    cfg = RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), minibatch_size=20, update_epochs=2,
                   target_kl=0.0, value_warmup=1, hidden=16, lr=1e-2)
    demos = DemoTransitions(obs=torch.randn(30, 10), actions=torch.rand(30, 3) * 2 - 1, rewards=torch.zeros(30),
                            next_obs=torch.randn(30, 10), terminated=torch.zeros(30, dtype=torch.bool), trajectories=1,
                            replayed=1)
    learner = DAPG(cfg, 10, 3, torch.device("cpu"), demos)
    policy, value = learner.policy, learner.value
    before_p = {k: v.clone() for k, v in policy.state_dict().items()}
    before_v = {k: v.clone() for k, v in value.state_dict().items()}
    stats = learner.update(_ppo_batch(policy, value), demo_weight=0.1, policy_frozen=frozen)
    moved_p = any(not torch.equal(before_p[k], v) for k, v in policy.state_dict().items())
    moved_v = any(not torch.equal(before_v[k], v) for k, v in value.state_dict().items())
    assert moved_v and moved_p == (not frozen)
    assert (stats["demo_loss"] == 0.0) == frozen  # the warm-up leaves the demo term out too


def test_value_warmup_is_for_ppo():
    with pytest.raises(ValueError, match="--value-warmup is for PPO's value function"):
        RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), algo="rlpd", value_warmup=2)
    with pytest.raises(ValueError, match="--value-warmup must be a finite number >= 0"):
        RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), value_warmup=-1)


def test_policy_lr_is_the_policys_alone_and_moves_it_less():
    shifts = {}
    obs = torch.randn(200, 10, generator=torch.Generator().manual_seed(2))
    for plr in (0.0, 3e-5):
        torch.manual_seed(0)
        cfg = RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), minibatch_size=20, update_epochs=2,
                       target_kl=0.0, policy_lr=plr)
        learner = DAPG(cfg, 10, 3, torch.device("cpu"))
        policy_group, value_group = learner.opt.param_groups
        assert policy_group["params"] == list(learner.policy.parameters()) and policy_group["lr"] == (plr or cfg.lr)
        assert value_group["params"] == list(learner.value.parameters()) and value_group["lr"] == cfg.lr
        with torch.no_grad():
            before = learner.policy.dist(obs).mean
        learner.update(_ppo_batch(learner.policy, learner.value), 0.0)
        with torch.no_grad():
            shifts[plr] = float((learner.policy.dist(obs).mean - before).abs().mean())
    assert 0 < shifts[3e-5] < shifts[0.0] / 3
    sac = RLPD(RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), algo="rlpd", policy_lr=1e-5), 10, 3,
               torch.device("cpu"))
    assert sac.actor_opt.param_groups[0]["lr"] == 1e-5 and sac.q_opt.param_groups[0]["lr"] == 3e-4


@pytest.mark.parametrize("squash", [False, True])
def test_the_warm_start_fits_a_grippers_commands_without_drifting_past_them(squash):
    """Demo actions at the bounds (a gripper's +-1): PPO's unsquashed mean is fitted itself, not through the clip to
    [-1, 1], which has no gradient past the bounds (a mean fitted through it drifted to +-13 here, +-40 in
    StackCube's warm start: the exploration noise then never let go)."""
    from dpr_models.rl.learner import bc_warm_start

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(512, 10, generator=g)
    act = torch.stack([0.1 * obs[:, 1], -0.05 * obs[:, 2], torch.sign(obs[:, 0])], 1)
    demos = DemoTransitions(obs=obs, actions=act, rewards=torch.zeros(512), next_obs=obs,
                            terminated=torch.zeros(512, dtype=torch.bool), trajectories=1, replayed=1)
    cfg = RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), algo="dapg" if not squash else "rlpd",
                   bc_epochs=150, bc_batch_size=64, policy_activation="relu")
    policy = GaussianPolicy(10, 3, 64, squash=squash, init_log_std=cfg.init_log_std, activation="relu")  # as Learner
    policy.norm.update(obs)
    bc_warm_start(policy, demos, cfg, torch.device("cpu"), torch.Generator().manual_seed(0))
    with torch.no_grad():
        a = policy.act(obs)
        assert float((a - act).pow(2).mean()) < 0.01
        if not squash:  # the Gaussian's mean itself sits at the commands: the demos stay likely under it
            assert float(policy.dist(obs).mean[:, 2].abs().max()) < 1.2
            assert float(policy.demo_nll(obs, act)) < 0
