"""What every learner of the experts is: the policy (what the expert loads) and the networks and optimizers that
train it, saved to and restored from a checkpoint's training.safetensors, and one iteration of its own rollout and
updates. The BC warm start that precedes them all is here too.

The learners, one per algorithm (train.py picks one by --algo): PPO (ppo.py) and DAPG (dapg.py: PPO + the demo
term), SAC (sac.py) and RLPD (rlpd.py: SAC + demo batches and the demo term).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tqdm import tqdm

from ..checkpoint import cpu_tensors, load_optimizer_tensors, optimizer_tensors
from .networks import GaussianPolicy


@dataclass
class Iteration:
    stats: dict[str, float]  # the means of its updates' losses (metrics.csv columns)
    obs: torch.Tensor        # (N, D) the envs' observation after its last step: where the next iteration goes on
    transitions: dict[str, torch.Tensor] | None = None  # the online transitions it added to a replay (saved in the
                                                        # run folder, which refills the replay on --resume)


class Learner:
    """The policy and the training state of one algorithm. A subclass builds its networks and optimizers after
    the policy (the order they draw their initial weights in), names them in modules() and optimizers(), and steps
    the envs in iterate()."""

    squash = False  # the policy's actions: Gaussian, clipped to [-1, 1] by the env (PPO) or tanh-squashed (SAC)
    replay = None   # an off-policy learner's replay buffer
    updates = 0     # gradient updates so far (SAC's critic warm-up counts them; saved in state.json)

    def __init__(self, cfg, obs_dim: int, act_dim: int, device: torch.device, demos=None):
        """`cfg`: an RLConfig; `demos`: the replayed DemoTransitions (what DAPG's and RLPD's demo terms draw on)."""
        self.cfg, self.device, self.demos = cfg, device, demos
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden, squash=self.squash, init_log_std=cfg.init_log_std,
                                     activation=cfg.activation).to(device)

    def modules(self) -> dict[str, torch.nn.Module]:
        """The networks besides the policy, by the prefix of their tensors in training.safetensors."""
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError

    def iterate(self, envs, obs: torch.Tensor, steps: int, iteration: int, generator: torch.Generator,
                on_step) -> Iteration:
        """Iteration `iteration` (1, 2, ...): `steps` steps of every env from `obs`, and the updates; on_step(Step)
        sees every env step."""
        raise NotImplementedError

    def extra_tensors(self) -> dict[str, torch.Tensor]:
        """Training state outside modules and optimizers (SAC's temperature)."""
        return {}

    def load_extra_tensors(self, t: dict[str, torch.Tensor]) -> None:
        pass

    def training_tensors(self) -> dict[str, torch.Tensor]:
        """Everything but the policy that a resume needs: training.safetensors."""
        t = {f"{n}.{k}": v for n, m in self.modules().items() for k, v in cpu_tensors(m.state_dict()).items()}
        t.update(self.extra_tensors())
        for n, o in self.optimizers().items():
            t.update({f"optim.{n}.{k}": v for k, v in optimizer_tensors(o).items()})
        return t

    def load_training(self, t: dict[str, torch.Tensor], updates: int) -> None:
        for n, m in self.modules().items():
            m.load_state_dict({k[len(n) + 1:]: v for k, v in t.items() if k.startswith(f"{n}.")})
        for n, o in self.optimizers().items():
            load_optimizer_tensors(o, {k[len(f"optim.{n}."):]: v for k, v in t.items() if k.startswith(f"optim.{n}.")})
        self.load_extra_tensors(t)
        self.updates = updates

    def finite(self) -> bool:
        """Whether every weight and statistic is finite (a diverged run stops before it checkpoints)."""
        ps = [*self.policy.parameters(), *self.policy.buffers(), *(p for m in self.modules().values() for p in m.parameters())]
        return all(bool(torch.isfinite(p).all()) for p in ps)


def bc_warm_start(policy: GaussianPolicy, demos, cfg, device: torch.device, gen: torch.Generator) -> float:
    """Fit the policy's mean action to the demos' actions (squared error); the std is left at exp(init_log_std),
    so exploration starts where RL expects it. Returns the last epoch's loss."""
    params = [p for n, p in policy.named_parameters() if n != "log_std"]
    opt = torch.optim.Adam(params, lr=1e-3)
    policy.set_exploration(cfg.init_log_std)
    obs, act = demos.obs.to(device), demos.actions.to(device)
    n, bs = len(obs), min(cfg.bc_batch_size, len(obs))
    loss_v = float("nan")
    for _ in tqdm(range(cfg.bc_epochs), desc="bc warm start", unit="epoch", disable=not cfg.progress,
                  dynamic_ncols=True, leave=False):
        perm = torch.randperm(n, generator=gen).to(device)
        total = 0.0
        for s in range(0, n, bs):
            idx = perm[s:s + bs]
            loss = policy.demo_mse(obs[idx], act[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        loss_v = total / n
    return loss_v
