"""SAC with demos in every batch (rlpd) or without (sac): the off-policy half of the experts.

RLPD (Ball et al. 2023) samples each batch half from the demos and half from the online replay, with LayerNorm
critics. ManiSkill's SAC baseline settings for PickCube (gamma 0.8, twin LayerNorm critics, bootstrapping at
every episode end) are kept. The decaying demo term of DAPG is added to the actor loss as well, so the
warm-started policy is not forgotten while the critics learn.
"""

from __future__ import annotations

import copy
import math

import torch

from .networks import GaussianPolicy, NonFinite, TwinQ

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")


class Replay:
    """A ring buffer of transitions (CPU tensors)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.data = {"obs": torch.zeros(capacity, obs_dim), "actions": torch.zeros(capacity, act_dim),
                     "rewards": torch.zeros(capacity), "next_obs": torch.zeros(capacity, obs_dim),
                     "terminated": torch.zeros(capacity, dtype=torch.bool)}

    def add(self, **batch: torch.Tensor) -> None:
        n = len(batch["obs"])
        idx = (torch.arange(n) + self.pos) % self.capacity
        for k in FIELDS:
            self.data[k][idx] = batch[k].detach().cpu().to(self.data[k].dtype)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.capacity, self.size + n)

    def sample(self, n: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        idx = torch.randint(self.size, (n,), generator=generator)
        return {k: v[idx] for k, v in self.data.items()}


class SAC:
    """The learner: the policy, twin critics and their targets, the temperature, three Adam optimizers."""

    def __init__(self, policy: GaussianPolicy, obs_dim: int, act_dim: int, cfg):
        self.cfg, self.policy = cfg, policy
        self.q = TwinQ(obs_dim, act_dim, cfg.hidden).to(next(policy.parameters()).device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.log_alpha = torch.nn.Parameter(torch.tensor(math.log(cfg.init_alpha), device=self.q_target.qs[0][0].weight.device))
        self.target_entropy = -float(act_dim)
        self.actor_opt = torch.optim.Adam(policy.parameters(), lr=cfg.actor_lr)
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)
        self.updates = 0

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"q": self.q, "q_target": self.q_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "q": self.q_opt, "alpha": self.alpha_opt}

    def update(self, batch: dict[str, torch.Tensor], demo: dict[str, torch.Tensor] | None, demo_weight: float) -> dict:
        cfg, pi = self.cfg, self.policy
        dev = self.log_alpha.device
        b = {k: v.to(dev) for k, v in batch.items()}
        alpha = self.log_alpha.exp().detach()
        obs_n, next_n = pi.norm(b["obs"]), pi.norm(b["next_obs"])
        with torch.no_grad():
            a2, logp2 = pi.sample_squashed(b["next_obs"])
            target = self.q_target(next_n, a2).min(0).values - alpha * logp2
            y = b["rewards"] + cfg.gamma * target  # bootstrap at every episode end (ManiSkill: "always")
        q_loss = (self.q(obs_n, b["actions"]) - y).pow(2).mean(1).sum()
        if not torch.isfinite(q_loss):
            raise NonFinite("the critic loss became non-finite")
        self.q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_opt.step()
        stats = {"critic_loss": float(q_loss.detach()), "alpha": float(alpha)}
        if self.updates >= cfg.critic_warmup:
            a, logp = pi.sample_squashed(b["obs"])
            q = self.q(obs_n.detach(), a).min(0).values
            actor_loss = (alpha * logp - q).mean()
            loss = actor_loss
            if demo is not None and demo_weight > 0:
                demo_loss = pi.demo_loss(demo["obs"].to(dev), demo["actions"].to(dev))
                loss = loss + demo_weight * demo_loss
                stats["demo_loss"] = float(demo_loss.detach())
            self.actor_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.actor_opt.step()
            self.q_opt.zero_grad(set_to_none=True)  # the actor's backward left gradients on the critics
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            stats.update(actor_loss=float(actor_loss.detach()), entropy=float(-logp.detach().mean()))
        with torch.no_grad():
            for p, pt in zip(self.q.parameters(), self.q_target.parameters()):
                pt.lerp_(p, cfg.tau)
        self.updates += 1
        return stats
