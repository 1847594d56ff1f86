"""Success rate of a state expert on held-out seeds (the demos' eval_seeds: disjoint from every demo seed).

Each episode starts from a rebuilt scene (as collect-demos' episodes do) and runs until success (ManiSkill
terminates on it) or the horizon; the policy acts with its mean action. success_rate is success_once, as for
the BC evaluation (the two rates are the same here: an episode ends at its first success).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dpr_data.loaders import OnlineObservations

from .envs import make_envs
from .networks import GaussianPolicy


def eval_seeds(dataset: Path, n: int, base: int = 0) -> list[int]:
    return OnlineObservations(dataset, normalize=False).eval_seeds(n, base)


def run_eval(policy: GaussianPolicy, envs, seeds: list[int], device: torch.device, horizon: int,
             progress: bool = False, desc: str = "eval") -> dict:
    """Episodes from `seeds` in `envs` (CpuEnvs or GpuEnvs); the results dict (see the module doc)."""
    n = envs.num_envs
    t0 = time.perf_counter()
    episodes = []
    bar = tqdm(total=len(seeds), unit="episode", desc=desc, disable=not progress, dynamic_ncols=True, leave=False)
    was = policy.training
    policy.eval()
    for start in range(0, len(seeds), n):
        chunk = seeds[start:start + n]
        padded = chunk + [chunk[-1]] * (n - len(chunk))
        obs = envs.reset(padded, reconfigure=True)
        live = torch.ones(n, dtype=torch.bool)
        ret = torch.zeros(n, dtype=torch.float64)
        steps = torch.zeros(n, dtype=torch.long)
        success = torch.zeros(n, dtype=torch.bool)
        for _ in range(horizon + 1):
            with torch.no_grad():
                a = policy.act(obs.to(device))
            st = envs.step(a)
            ret += torch.where(live, st.reward.cpu().double(), 0.0)
            steps += live.long()
            done = (st.terminated | st.truncated).cpu()
            success |= live & st.success.cpu()
            live &= ~done
            obs = st.obs
            if not live.any():
                break
        for i, s in enumerate(chunk):
            episodes.append({"seed": int(s), "success_once": bool(success[i]), "success_at_end": bool(success[i]),
                             "return": float(ret[i]), "steps": int(steps[i]),
                             "first_success_step": int(steps[i]) if success[i] else -1})
        bar.update(len(chunk))
    bar.close()
    policy.train(was)
    seconds = time.perf_counter() - t0
    rate = lambda k: float(np.mean([e[k] for e in episodes]))  # noqa: E731
    return {"success_rate": rate("success_once"), "success_rate_metric": "success_once",
            "success_once": rate("success_once"), "success_at_end": rate("success_at_end"),
            "mean_return": rate("return"), "episodes": len(episodes), "max_episode_steps": horizon,
            "seeds": [int(s) for s in seeds], "seconds": seconds,
            "env_steps_per_s": sum(e["steps"] for e in episodes) / max(seconds, 1e-9), "per_episode": episodes}


class Evaluator:
    """The evaluations during a run: its held-out seeds, played in env processes (or a GPU batch) made at the first
    evaluation and kept for the others."""

    def __init__(self, cfg, control_mode: str, seeds: list[int], device: torch.device):
        self.cfg, self.control_mode, self.seeds, self.device = cfg, control_mode, seeds, device
        self.envs = None

    def __call__(self, policy: GaussianPolicy, iteration: int) -> dict:
        cfg = self.cfg
        if self.envs is None:
            n = cfg.eval_workers if cfg.sim_backend == "physx_cpu" else cfg.eval_episodes
            self.envs = make_envs(cfg.task, self.control_mode, cfg.max_episode_steps, n, cfg.sim_backend, self.device)
        res = run_eval(policy, self.envs, self.seeds, self.device, cfg.max_episode_steps, cfg.progress)
        res.update(task=cfg.task, iteration=iteration, algo=cfg.algo)
        return res

    def close(self) -> None:
        if self.envs is not None:
            self.envs.close()
            self.envs = None
