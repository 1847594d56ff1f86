"""A `dpr-train rl` run as a collect-demos expert (`--expert rl:RUN`; entry points `rl`, and `dapg` and `rlpd`, the
earlier prefixes, which load any rl run too: see dpr_data/maniskill/experts/policy.py for the interface) and its
evaluation (`dpr-train eval --policy RUN`).

The expert reads the simulator's state, whatever the recording env renders: image_size, shader and cameras
are None / empty (it constrains none of them) and it acts in the control mode it was trained in. Which algorithm
made it comes from its config.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from dpr_data.loaders import DataError

from ..checkpoint import resolve_run_checkpoint, run_folder, shown_checkpoint
from .config import ALGOS
from .envs import make_envs, state_obs
from .evaluate import eval_seeds, run_eval
from .networks import GaussianPolicy


def resolve(path: Path, which: str = "best") -> Path:
    """A checkpoint folder (policy.safetensors + config.json), or RUN/checkpoints/<which> (best falls back to last)."""
    return resolve_run_checkpoint(path, which, "policy.safetensors", "rl")


def load_state_policy(checkpoint: Path, device: str | torch.device = "cpu") -> tuple[GaussianPolicy, dict]:
    try:
        cfg = json.loads((checkpoint / "config.json").read_text())
        policy = GaussianPolicy(int(cfg["obs_dim"]), int(cfg["act_dim"]), int(cfg["hidden"]), bool(cfg["squash"]),
                                activation=cfg.get("activation"))  # absent in a run made before the option: the default
        policy.load_state_dict(load_file(str(checkpoint / "policy.safetensors"), device="cpu"))
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, SafetensorError) as e:
        raise ValueError(f"{checkpoint}: not an rl checkpoint ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    return policy.to(device).eval(), cfg


def evaluated_success(checkpoint: Path) -> float | None:
    """The success rate the run's evaluation gave this checkpoint (on seeds held out from the demos; its state.json
    names the best evaluation so far, this checkpoint's own when it is the best), or None where none did."""
    try:
        state = json.loads((checkpoint / "state.json").read_text())
        best = state["best"]
        return float(best["success_rate"]) if best and best["iteration"] == state["iteration"] else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


class StateExpert:
    """Acts with a state policy: the recording env's state observation in, a (a,) action out."""

    image_size = None
    shader = None
    cameras: list[str] = []
    depth = False

    def __init__(self, path: str | Path):
        self.checkpoint = resolve(Path(path))
        self.policy, cfg = load_state_policy(self.checkpoint)
        if cfg.get("algo") not in ALGOS:
            raise ValueError(f"{self.checkpoint / 'config.json'}: algo {cfg.get('algo')!r} is not one of "
                             f"{', '.join(ALGOS)} (not a dpr-train rl run?)")
        self.task, self.control_mode, self.algo = cfg["task"], cfg["control_mode"], cfg["algo"]
        self.obs_dim, self.action_dim = int(cfg["obs_dim"]), int(cfg["act_dim"])
        self.success_rate = evaluated_success(self.checkpoint)

    def act(self, obs, env) -> np.ndarray:
        s = state_obs(env)
        if s.shape[-1] != self.obs_dim:
            raise ValueError(f"{self.checkpoint}: trained on {self.obs_dim}-D states, the env gives {s.shape[-1]}-D")
        with torch.no_grad():
            return self.policy.act(torch.from_numpy(s).float()).numpy()[0]


def load_rl(path: str) -> StateExpert:
    """The `dpr.experts` loader of `rl:RUN`, and of `dapg:RUN` and `rlpd:RUN` (its earlier names): any rl run."""
    return StateExpert(path)


load_dapg = load_rlpd = load_rl  # the entry points' earlier names


def evaluate_run(cmd) -> tuple[dict, Path]:
    """`dpr-train eval --policy RUN` on an rl run: state envs, seeds disjoint from the demos'."""
    from ..devices import resolve_device, torch_threads

    opts = cmd.evaluation
    if opts.end_at_success or opts.seeds != "held-out":
        raise ValueError(f"{cmd.policy}: an rl run evaluates on held-out seeds over the whole horizon; "
                         "--end-at-success and --seeds train are for bc policies")
    ckpt = resolve(Path(cmd.policy), cmd.checkpoint)
    policy, cfg = load_state_policy(ckpt)
    run_dir = run_folder(ckpt)
    dataset = Path(cmd.demos) if cmd.demos else run_dir / "dataset"
    seeds = eval_seeds(dataset, opts.episodes, opts.eval_seed)
    horizon = opts.max_episode_steps or int(cfg["max_episode_steps"])
    device = resolve_device(cmd.device) if opts.sim_backend == "physx_cuda" else torch.device("cpu")
    n = opts.workers if opts.sim_backend == "physx_cpu" else opts.episodes
    envs = make_envs(cfg["task"], cfg["control_mode"], horizon, n, opts.sim_backend, device)
    try:
        if envs.act_dim != int(cfg["act_dim"]):
            raise DataError(f"{ckpt}: the policy outputs {cfg['act_dim']}-D actions, but {cfg['task']} in "
                            f"{cfg['control_mode']} takes {envs.act_dim}-D actions")
        with torch_threads(1):  # as in training's evaluations: the same floats, so the same episodes
            res = run_eval(policy.to(device), envs, seeds, device, horizon, cmd.progress, desc=f"eval {cfg['task']}")
    finally:
        envs.close()
    out = Path(cmd.out) if cmd.out else run_dir / f"eval-{ckpt.name}.json"
    res.update(task=cfg["task"], checkpoint=shown_checkpoint(ckpt, out), iteration=cfg.get("iteration"), algo=cfg["algo"],
               eval_seed=opts.eval_seed, sim_backend=opts.sim_backend, workers=opts.workers)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    return res, out
