"""The expert's policy networks: the activation option, saved and loaded with the checkpoint's config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from dpr_models.rl.config import RLConfig
from dpr_models.rl.expert import load_state_policy
from dpr_models.rl.networks import GaussianPolicy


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
    with pytest.raises(ValueError, match="not a dapg checkpoint"):
        load_state_policy(tmp_path / "new")
