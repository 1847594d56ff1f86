"""DAPG (Rajeswaran et al. 2018): PPO plus the demos' log-likelihood, weighted lambda0 * lambda1^k at iteration k
(RLConfig.demo_weight_at), after a BC warm start.

mjrl takes NPG steps on that objective; here it is PPO's clipped surrogate plus the weighted demo negative
log-likelihood, as ManiSkill2-Learn's DAPG does. That term is all DAPG adds to ppo.PPO.
"""

from __future__ import annotations

import torch

from .ppo import PPO


class DAPG(PPO):
    """--algo dapg: PPO whose every minibatch also fits a minibatch of demo actions (`demos` is required)."""

    def demo_term(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """The mean negative log-likelihood of `n` demo actions, drawn uniformly, under the policy."""
        dev = self.policy.norm.mean.device
        j = torch.randint(len(self.demos), (n,), generator=generator).to(dev)
        return self.policy.demo_nll(self.demos.obs[j].to(dev), self.demos.actions[j].to(dev))
