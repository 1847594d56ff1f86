"""PPO, the on-policy learner (dapg.py adds DAPG's demo term to it): its rollout, GAE and clipped updates.

The policy is mjrl's Gaussian MLP with a state-independent std; the baseline a value MLP, both under one Adam
(the policy's parameter group first). `PPO.update` is plain PPO on a batch; DAPG adds the demo term through
`demo_term`, which here is nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .learner import Iteration, Learner
from .networks import NonFinite, ValueNet


@dataclass
class Batch:
    obs: torch.Tensor      # (T, N, D)
    actions: torch.Tensor  # (T, N, a) the sampled (unclipped) actions
    logp: torch.Tensor     # (T, N)
    values: torch.Tensor   # (T, N)
    rewards: torch.Tensor  # (T, N), with gamma * V(final obs) added where an episode ended
    dones: torch.Tensor    # (T, N) float: an episode ended at this step
    next_value: torch.Tensor  # (N,) V of the observation after the last step


def gae(b: Batch, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns), both (T, N); the chain is cut where an episode ended."""
    T = b.rewards.shape[0]
    adv = torch.zeros_like(b.rewards)
    last = torch.zeros_like(b.next_value)
    for t in reversed(range(T)):
        nv = b.next_value if t == T - 1 else b.values[t + 1]
        notdone = 1.0 - b.dones[t]
        delta = b.rewards[t] + gamma * nv * notdone - b.values[t]
        last = delta + gamma * lam * notdone * last
        adv[t] = last
    return adv, adv + b.values


class PPO(Learner):
    """--algo ppo: the policy and its value baseline learn from their own rollouts alone."""

    def __init__(self, cfg, obs_dim: int, act_dim: int, device: torch.device, demos=None):
        super().__init__(cfg, obs_dim, act_dim, device, demos)
        self.value = ValueNet(obs_dim, cfg.hidden).to(device)
        # the policy's group first: the saved state is by parameter index, the same as with one group
        self.opt = torch.optim.Adam([{"params": list(self.policy.parameters()), "lr": cfg.actor_lr},
                                     {"params": list(self.value.parameters())}], lr=cfg.lr, eps=1e-5)

    def modules(self) -> dict[str, nn.Module]:
        return {"value": self.value}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def iterate(self, envs, obs: torch.Tensor, steps: int, iteration: int, generator: torch.Generator,
                on_step) -> Iteration:
        cfg = self.cfg
        batch, obs = self.collect(envs, obs, steps, on_step)
        stats = self.update(batch, cfg.demo_weight_at(iteration), generator, policy_frozen=cfg.policy_frozen(iteration))
        # after the update: its ratios compare log-probabilities under the normaliser of the rollout
        if cfg.online_norm:
            self.policy.norm.update(batch.obs.reshape(-1, batch.obs.shape[-1]))
        return Iteration(stats, obs)

    def collect(self, envs, obs: torch.Tensor, steps: int, on_step=None) -> tuple[Batch, torch.Tensor]:
        """`steps` steps of every env; returns (Batch, the next observation). on_step(Step) sees every env step."""
        policy, value, gamma = self.policy, self.value, self.cfg.gamma
        cols = {k: [] for k in ("obs", "actions", "logp", "values", "rewards", "dones")}
        for _ in range(steps):
            with torch.no_grad():
                d = policy.dist(obs)
                a = d.sample()
                v = value(policy.norm(obs))
            if not torch.isfinite(a).all():
                raise NonFinite("the policy's action became non-finite")
            envs.step_async(a.clamp(-1.0, 1.0))
            st = envs.step_wait()
            done = st.terminated | st.truncated
            r = st.reward.clone()
            if done.any():  # bootstrap every ended episode from its last state (ManiSkill's PPO, partial resets)
                with torch.no_grad():
                    r[done] += gamma * value(policy.norm(st.final_obs[done]))
            for k, x in (("obs", obs), ("actions", a), ("logp", d.log_prob(a).sum(-1)), ("values", v), ("rewards", r),
                         ("dones", done.float())):
                cols[k].append(x)
            if on_step is not None:
                on_step(st)
            obs = st.obs
        with torch.no_grad():
            nv = value(policy.norm(obs))
        return Batch(**{k: torch.stack(v) for k, v in cols.items()}, next_value=nv), obs

    def demo_term(self, n: int, generator: torch.Generator | None) -> torch.Tensor | None:
        """The loss a minibatch of `n` adds besides PPO's, before its weight (DAPG's demo term); None: none."""
        return None

    def update(self, b: Batch, demo_weight: float = 0.0, generator: torch.Generator | None = None,
               policy_frozen: bool = False) -> dict:
        """PPO epochs over the batch, with demo_weight x demo_term beside each minibatch where demo_weight > 0.
        policy_frozen: the value loss alone (a value warm-up): the policy's parameters get no gradient and stay."""
        policy, value, opt, cfg = self.policy, self.value, self.opt, self.cfg
        adv, ret = gae(b, cfg.gamma, cfg.gae_lambda)
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
        obs, act, logp0, adv, ret = flat(b.obs), flat(b.actions), flat(b.logp), flat(adv), flat(ret)
        n = len(obs)
        mb = min(cfg.minibatch_size, n)
        stats = {"pg_loss": 0.0, "value_loss": 0.0, "demo_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0}
        count = 0
        dev = obs.device
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(n, generator=generator).to(dev)
            kl_stop = False
            for s in range(0, n - mb + 1, mb):
                idx = perm[s:s + mb]
                d = policy.dist(obs[idx])
                logp = d.log_prob(act[idx]).sum(-1)
                ratio = (logp - logp0[idx]).exp()
                a = adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                v_loss = 0.5 * (value(policy.norm(obs[idx])) - ret[idx]).pow(2).mean()
                ent = d.entropy().sum(-1).mean()
                loss = cfg.vf_coef * v_loss if policy_frozen else pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
                demo_loss = torch.zeros((), device=dev)
                if demo_weight > 0 and not policy_frozen:
                    term = self.demo_term(mb, generator)
                    if term is not None:
                        demo_loss = term
                        loss = loss + demo_weight * demo_loss
                if not torch.isfinite(loss):
                    raise NonFinite("the PPO loss became non-finite")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], 0.5)
                opt.step()
                with torch.no_grad():
                    kl = ((ratio - 1) - (logp - logp0[idx])).mean().item()
                for k, v in (("pg_loss", pg), ("value_loss", v_loss), ("demo_loss", demo_loss), ("entropy", ent)):
                    stats[k] += float(v.detach())
                stats["approx_kl"] += kl
                count += 1
                if cfg.target_kl and kl > cfg.target_kl:
                    kl_stop = True
                    break
            if kl_stop:
                break
        return {k: v / max(1, count) for k, v in stats.items()}
