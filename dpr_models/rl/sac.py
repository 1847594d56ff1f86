"""SAC, the off-policy learner (rlpd.py adds RLPD's demo batches and demo term to it): its replay, its rollout
with the updates interleaved, and the update.

ManiSkill's SAC baseline settings for PickCube are kept: gamma 0.8, twin LayerNorm critics, bootstrapping at every
episode end, the temperature tuned towards an entropy of -action_dim. The env steps while the learner updates.
"""

from __future__ import annotations

import copy
import math

import torch

from .learner import Iteration, Learner
from .networks import NonFinite, TwinQ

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


class SAC(Learner):
    """--algo sac: a tanh-squashed policy, twin critics and their Polyak targets, the entropy temperature, three Adam
    optimizers, and the online replay; every batch from the replay."""

    squash = True

    def __init__(self, cfg, obs_dim: int, act_dim: int, device: torch.device, demos=None):
        super().__init__(cfg, obs_dim, act_dim, device, demos)
        self.q = TwinQ(obs_dim, act_dim, cfg.hidden).to(device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.log_alpha = torch.nn.Parameter(torch.tensor(math.log(cfg.init_alpha), device=device))
        self.target_entropy = -float(act_dim)
        self.actor_opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.actor_lr)
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)
        self.replay = Replay(cfg.buffer_size, obs_dim, act_dim)
        self.pending = 0.0  # updates owed to the env steps taken (the update-to-data ratio), carried across steps

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"q": self.q, "q_target": self.q_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "q": self.q_opt, "alpha": self.alpha_opt}

    def extra_tensors(self) -> dict[str, torch.Tensor]:
        return {"log_alpha": self.log_alpha.detach().cpu().reshape(1)}

    def load_extra_tensors(self, t: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(t["log_alpha"].reshape(()))

    def sample(self, generator: torch.Generator) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor] | None]:
        """One update's batch of transitions, and the demo batch its actor's demo term fits (None: no demo term)."""
        return self.replay.sample(self.cfg.batch_size, generator), None

    def iterate(self, envs, obs: torch.Tensor, steps: int, iteration: int, generator: torch.Generator,
                on_step) -> Iteration:
        """The rollout: each env step is sent, the updates it is owed run while the envs step, then its transitions
        join the replay. Updates begin once the replay holds --learning-starts transitions."""
        cfg = self.cfg
        w = cfg.demo_weight_at(iteration)
        chunk: dict[str, list] = {f: [] for f in FIELDS}
        sums: dict[str, float] = {}
        n_upd = 0
        for _ in range(steps):
            with torch.no_grad():
                a, _ = self.policy.sample_squashed(obs)
            if not torch.isfinite(a).all():
                raise NonFinite("the policy's action became non-finite")
            envs.step_async(a)  # the env steps while the learner updates
            if self.replay.size >= cfg.learning_starts:
                self.pending += envs.num_envs * cfg.updates_per_step
                while self.pending >= 1.0:
                    batch, demo = self.sample(generator)
                    for key, v in self.update(batch, demo, w).items():
                        sums[key] = sums.get(key, 0.0) + v
                    n_upd += 1
                    self.pending -= 1.0
            st = envs.step_wait()
            on_step(st)
            t = {"obs": obs, "actions": a, "rewards": st.reward, "next_obs": st.final_obs, "terminated": st.terminated}
            for f in FIELDS:
                chunk[f].append(t[f].detach().cpu())
            self.replay.add(**t)
            obs = st.obs
        transitions = {f: torch.cat(v) for f, v in chunk.items()}
        if cfg.online_norm:
            self.policy.norm.update(transitions["obs"].to(self.device))
        return Iteration({key: v / max(1, n_upd) for key, v in sums.items()}, obs, transitions)

    def update(self, batch: dict[str, torch.Tensor], demo: dict[str, torch.Tensor] | None = None,
               demo_weight: float = 0.0) -> dict:
        """One gradient step of the critics on `batch` (FIELDS, (B, ...)), then, past --critic-warmup updates, of the
        actor (plus demo_weight x the squared error of its actions to `demo`'s) and of the temperature; the targets
        move --tau of the way to the critics."""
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
