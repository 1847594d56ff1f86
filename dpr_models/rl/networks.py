"""The expert's networks: observation normaliser, Gaussian MLP policy (mjrl's gaussian_mlp; tanh-squashed for
SAC), value MLP (PPO's baseline) and a twin Q ensemble with LayerNorm (SAC/RLPD)."""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import NonFinite  # noqa: F401  (raised by the RL trainers, named here for them)


def mlp(i: int, o: int, hidden: int, act: type[nn.Module] = nn.Tanh, layer_norm: bool = False,
        out_gain: float = 1.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = i
    for _ in range(3):
        lin = nn.Linear(d, hidden)
        nn.init.orthogonal_(lin.weight, math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers += [lin, *([nn.LayerNorm(hidden)] if layer_norm else []), act()]
        d = hidden
    out = nn.Linear(d, o)
    nn.init.orthogonal_(out.weight, out_gain)
    nn.init.zeros_(out.bias)
    return nn.Sequential(*layers, out)


class ObsNormalizer(nn.Module):
    """Running mean/variance of the observations (Chan's parallel update); saved with the policy."""

    def __init__(self, dim: int, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.numel()).float()
        n = x.shape[0]
        if n == 0:
            return
        m, v = x.mean(0), x.var(0, unbiased=False)
        tot = self.count + n
        delta = m - self.mean
        self.mean += delta * (n / tot).float()
        self.var.copy_((self.var * self.count.float() + v * n + delta.pow(2) * (self.count * n / tot).float()) / tot.float())
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # a floor on the scale: dimensions nearly constant in the statistics (joint velocities of slow demos)
        # must not turn small online deviations into huge inputs
        return ((x - self.mean) / torch.sqrt(self.var).clamp_min(1e-2)).clamp(-self.clip, self.clip)


ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


class GaussianPolicy(nn.Module):
    """obs (N, D) -> a Normal over actions (N, a). squash=False (PPO): state-independent log std, the mean is the
    action (clipped to [-1, 1] by the env's space); squash=True (SAC): state-dependent log std, tanh-squashed.
    `activation` (tanh, relu) of the hidden layers: None is Tanh unsquashed (mjrl's), ReLU squashed (SAC's)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, squash: bool, init_log_std: float = -0.5,
                 activation: str | None = None):
        super().__init__()
        self.squash = squash
        self.norm = ObsNormalizer(obs_dim)
        name = activation or ("relu" if squash else "tanh")
        if name not in ACTIVATIONS:
            raise ValueError(f"activation {name!r}: choose one of {', '.join(ACTIVATIONS)}")
        act = ACTIVATIONS[name]
        if squash:
            self.net = mlp(obs_dim, 2 * act_dim, hidden, act, out_gain=0.01)
        else:
            self.net = mlp(obs_dim, act_dim, hidden, act, out_gain=0.01)
            self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        out = self.net(self.norm(obs))
        if self.squash:
            mean, log_std = out.chunk(2, dim=-1)
            log_std = log_std.clamp(-5.0, 2.0)
        else:
            mean, log_std = out, self.log_std.expand_as(out)
        return torch.distributions.Normal(mean, log_std.exp(), validate_args=False)  # NaNs: checked by the caller

    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """Actions in [-1, 1] (ManiSkill's normalised action spaces)."""
        d = self.dist(obs)
        u = d.mean if deterministic else d.sample()
        return torch.tanh(u) if self.squash else u.clamp(-1.0, 1.0)

    def sample_squashed(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SAC: reparameterised tanh-Gaussian actions and their log-probabilities (N,)."""
        d = self.dist(obs)
        u = d.rsample()
        a = torch.tanh(u)
        logp = d.log_prob(u).sum(-1) - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return a, logp

    def demo_nll(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Mean negative log-likelihood of demo actions (N, a) in [-1, 1] under the Gaussian (DAPG's demo term)."""
        return -self.dist(obs).log_prob(actions).sum(-1).mean()

    def demo_mse(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Squared error of the deterministic action to demo actions (N, a), summed over action dimensions: the
        warm start, and the demo term of the squashed (SAC) policy, whose likelihood would fight the entropy
        bonus by shrinking the std. Unsquashed (PPO), the Gaussian's own mean is fitted, not its clip to [-1, 1]:
        the clip has no gradient past +-1, so a mean fitted through it (a gripper's +-1 commands) drifts without
        bound (StackCube's warm start: gripper means of +-40, which the exploration noise never brings back
        across 0 to let go, and a demo negative log-likelihood of 1800)."""
        if self.squash:
            return (self.act(obs) - actions).pow(2).sum(-1).mean()
        return (self.dist(obs).mean - actions).pow(2).sum(-1).mean()

    def demo_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.demo_mse(obs, actions) if self.squash else self.demo_nll(obs, actions)

    @torch.no_grad()
    def set_exploration(self, log_std: float) -> None:
        """Exploration noise of a warm-started policy: the std of a squashed policy's head starts at exp(log_std)."""
        if self.squash:
            out = self.net[-1]
            half = out.out_features // 2
            out.weight[half:].zero_()
            out.bias[half:].fill_(log_std)


class ValueNet(nn.Module):
    def __init__(self, obs_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden, nn.Tanh)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return self.net(obs_n).squeeze(-1)


class TwinQ(nn.Module):
    """Two Q networks with LayerNorm (as ManiSkill's SAC baseline and RLPD); forward -> (2, N)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.qs = nn.ModuleList([mlp(obs_dim + act_dim, 1, hidden, nn.ReLU, layer_norm=True) for _ in range(2)])

    def forward(self, obs_n: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs_n, a], -1)
        return torch.stack([q(x).squeeze(-1) for q in self.qs])
