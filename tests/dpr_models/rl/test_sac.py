"""The SAC update on a tiny batch, against its textbook form computed here: the critics' target (bootstrapped at
every episode end), the temperature moving towards the target entropy, the targets Polyak-averaged by tau, the
critic warm-up; and RLPD's batches, half demo transitions. No simulator."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from dpr_models.rl.config import RLConfig
from dpr_models.rl.demos import DemoTransitions
from dpr_models.rl.rlpd import RLPD
from dpr_models.rl.sac import SAC

OBS, ACT, B = 5, 2, 4


def _learner(cls=SAC, demos=None, **kw) -> SAC:
    torch.manual_seed(0)
    opts = dict(hidden=8, gamma=0.8, tau=0.25, init_alpha=0.1, batch_size=B, buffer_size=16) | kw
    cfg = RLConfig(task="PickCube-v1", demos=Path("d"), out=Path("o"), algo="rlpd" if cls is RLPD else "sac", **opts)
    return cls(cfg, OBS, ACT, torch.device("cpu"), demos)


def _batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(3)
    return {"obs": torch.randn(B, OBS, generator=g), "actions": torch.rand(B, ACT, generator=g) * 2 - 1,
            "rewards": torch.tensor([0.0, 0.5, 1.0, -0.25]), "next_obs": torch.randn(B, OBS, generator=g),
            "terminated": torch.tensor([False, True, False, True])}


def _twin(q, obs, a) -> torch.Tensor:
    """(2, B): both critics' values, each net on [obs, a] (a fresh normaliser is the identity on these inputs)."""
    return torch.stack([net(torch.cat([obs, a], -1)).squeeze(-1) for net in q.qs])


def test_the_critic_loss_is_the_squared_error_to_the_soft_bellman_target_bootstrapped_at_every_end():
    sac = _learner(critic_warmup=10)
    b = _batch()
    with torch.no_grad():  # the target by hand: y = r + gamma * (min_i Q'_i(s', a') - alpha * log pi(a'|s'))
        mean, log_std = sac.policy.net(b["next_obs"]).chunk(2, -1)
        torch.manual_seed(7)
        u = mean + log_std.clamp(-5, 2).exp() * torch.randn(B, ACT)  # the reparameterised draw the update makes
        a2 = torch.tanh(u)
        # log-density of a = tanh(u): the Gaussian's at u minus log |da/du| = log(1 - tanh(u)^2)
        logp2 = (torch.distributions.Normal(mean, log_std.clamp(-5, 2).exp()).log_prob(u)
                 - torch.log(1 - a2.pow(2))).sum(-1)
        y = b["rewards"] + 0.8 * (_twin(sac.q_target, b["next_obs"], a2).min(0).values - 0.1 * logp2)
        # ManiSkill's "always" bootstrap: the terminated rows (1 and 3) are bootstrapped as the others are
        want = (_twin(sac.q, b["obs"], b["actions"]) - y).pow(2).mean(1).sum()
    torch.manual_seed(7)
    stats = sac.update(b)
    assert stats["critic_loss"] == pytest.approx(float(want), rel=1e-5)
    assert stats["alpha"] == pytest.approx(0.1)


def test_the_targets_move_tau_of_the_way_to_the_critics_after_each_update():
    sac = _learner(critic_warmup=10)
    before = [p.detach().clone() for p in sac.q_target.parameters()]
    assert all(torch.equal(p, t) for p, t in zip(sac.q.parameters(), before))  # the targets start as copies
    for _ in range(2):
        old = [p.detach().clone() for p in sac.q_target.parameters()]
        sac.update(_batch())
        for t, o, q in zip(sac.q_target.parameters(), old, sac.q.parameters()):
            torch.testing.assert_close(t, 0.75 * o + 0.25 * q)  # tau 0.25, towards the critics after their step
    assert not all(torch.equal(p, t) for p, t in zip(sac.q_target.parameters(), before))
    assert not any(p.requires_grad for p in sac.q_target.parameters())


@pytest.mark.parametrize("target, direction", [(1000.0, 1), (-1000.0, -1)])
def test_the_temperature_rises_while_the_entropy_is_below_its_target_and_falls_above(target, direction):
    """alpha's loss -log(alpha) * (log pi + target) has the gradient -(E[log pi] + target): an entropy below the target
    (E[-log pi] < target) raises alpha, so the policy is pushed to explore more; above it, alpha falls."""
    sac = _learner(critic_warmup=0)
    sac.target_entropy = target
    before = float(sac.log_alpha.detach())
    stats = sac.update(_batch())
    assert math.isfinite(stats["entropy"])
    assert (float(sac.log_alpha.detach()) - before) * direction > 0
    assert float(sac.log_alpha.detach()) - before == pytest.approx(direction * 3e-4, rel=1e-3)  # Adam's first step: lr


def test_the_actor_and_temperature_wait_for_the_critic_warmup():
    sac = _learner(critic_warmup=2)
    policy = {k: v.clone() for k, v in sac.policy.state_dict().items()}
    q = [p.detach().clone() for p in sac.q.parameters()]
    alpha = float(sac.log_alpha.detach())
    for i in range(3):
        stats = sac.update(_batch())
        moved = any(not torch.equal(policy[k], v) for k, v in sac.policy.state_dict().items())
        assert ("actor_loss" in stats) == moved == (i == 2) and (float(sac.log_alpha.detach()) != alpha) == (i == 2)
    assert sac.updates == 3 and any(not torch.equal(a, b) for a, b in zip(q, sac.q.parameters()))


def test_rlpd_batches_are_half_demo_transitions_as_stepped_and_its_demo_term_sees_the_experts_actions():
    n = 6
    obs = torch.arange(n * OBS, dtype=torch.float32).reshape(n, OBS) + 100  # demo rows, told apart by value
    labels, stepped = torch.full((n, ACT), 0.5), torch.full((n, ACT), -0.5)  # a DART build: the two differ
    demos = DemoTransitions(obs=obs, actions=labels, rewards=torch.ones(n), next_obs=obs + 1,
                            terminated=torch.zeros(n, dtype=torch.bool), trajectories=1, replayed=1, stepped=stepped)
    rlpd = _learner(RLPD, demos, batch_size=B + 1)  # 5: 3 online, 2 demo
    rlpd.replay.add(**_batch())
    batch, demo = rlpd.sample(torch.Generator().manual_seed(0))
    assert {k: tuple(v.shape) for k, v in batch.items()} == {"obs": (5, OBS), "actions": (5, ACT), "rewards": (5,),
                                                             "next_obs": (5, OBS), "terminated": (5,)}
    assert (batch["obs"][:3] < 100).all() and (batch["obs"][3:] >= 100).all()
    assert torch.equal(batch["actions"][3:], stepped[:2]) and torch.equal(demo["actions"], labels[:2])
    torch.testing.assert_close(demo["obs"], batch["obs"][3:])
    plain, no_demo = SAC.sample(rlpd, torch.Generator().manual_seed(0))  # SAC's own: the whole batch online
    assert no_demo is None and len(plain["obs"]) == 5 and (plain["obs"] < 100).all()
