"""A saved policy as an expert (`collect-demos --expert NAME:PATH`), through a small plugin interface.

dpr_data never imports model code. A package that can act as an expert registers a loader under the entry
point group `dpr.experts` (dpr itself, in pyproject.toml: `policy` for BC runs; `rl` for any run of `dpr-train
rl`, its algorithm read from the run's config, and `dapg` and `rlpd`, the earlier names, loading any such run
too); `--expert NAME:PATH` calls loader NAME with PATH, which returns an object with

    task: str                the task it was trained on
    control_mode: str        the action space it acts in (the recording env is made in it)
    image_size: int | None   side of the camera images it was trained on (None: it reads no images)
    shader: str | None       the camera shader pack of its training images (None: any)
    cameras: list[str]       the views it reads (a subset of the env's; empty for a state expert)
    depth: bool              whether it reads depth (the recording env then renders rgbd)
    action_dim: int          (optional) the width of its actions, checked against the recording env's up front
    success_rate: float      (optional) its evaluated success rate in (0, 1], or None: the default
                             --max-attempts allows for it (see CollectDemosConfig.attempts_cap)
    act(obs, env) -> (a,)    one action from the env's raw (batched) observation (a state expert reads the
                             simulator's state from `env` instead)

The rollout runs in the recording env itself, so images, proprioception and actions all come from the one
pass that produced them; it ends at the first success or at --max-episode-steps.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol

import numpy as np

from ...errors import ConfigError
from ..trajectory import Trajectory

GROUP = "dpr.experts"


class PolicyExpert(Protocol):
    task: str
    control_mode: str
    image_size: int
    shader: str
    cameras: list[str]
    depth: bool

    def act(self, obs, env) -> np.ndarray: ...


def expert_names() -> list[str]:
    """The loaders registered under the dpr.experts entry points."""
    return sorted({ep.name for ep in entry_points(group=GROUP)})


def load_expert(path: str | Path, name: str = "policy") -> PolicyExpert:
    """The expert saved at `path`, loaded by the `dpr.experts` entry point `name`."""
    found = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not found:
        raise ConfigError(f"--expert {name}:{path}: no '{name}' loader registered under the '{GROUP}' entry points "
                          "(reinstall dpr: `make setup`)")
    try:
        return found[0].load()(str(path))
    except (ValueError, OSError, KeyError) as e:  # no checkpoint there, unreadable weights, a foreign config
        raise ConfigError(f"--expert {name}:{path}: {e}") from None


def check_compatible(expert: PolicyExpert, task: str, control_mode: str, image_size: int, depth: bool, shader: str,
                     where: str, cameras: bool = True) -> None:
    """The recording settings must be those the policy was trained with (one line naming the flag otherwise)."""
    if expert.task != task:
        raise ConfigError(f"{where}: the policy was trained on {expert.task}, not {task}")
    if expert.cameras and not cameras:
        raise ConfigError(f"{where}: the policy reads the {', '.join(expert.cameras)} views; drop --no-cameras")
    if expert.shader is not None and expert.shader != shader:
        raise ConfigError(f"{where}: the policy's images were rendered with the {expert.shader!r} shader; pass "
                          f"--shader {expert.shader}")
    if expert.control_mode != control_mode:
        raise ConfigError(f"{where}: the policy acts in {expert.control_mode}; pass --control-mode {expert.control_mode}")
    if expert.image_size is not None and expert.image_size != image_size:
        raise ConfigError(f"{where}: the policy was trained on {expert.image_size} px images; pass --image-size "
                          f"{expert.image_size}")
    if expert.depth and not depth:
        raise ConfigError(f"{where}: the policy reads depth; pass --depth")


def rollout(expert: PolicyExpert, record, task: str, seed: int, max_steps: int, depth: bool, source: str) -> Trajectory:
    """Roll the expert out in `record` (a StepRecorder) from `seed`; stops at the first success."""
    raw, _ = record.reset(seed=seed, options={"reconfigure": True})
    for _ in range(max_steps):
        raw, _, _, _, info = record.step(expert.act(raw, record))
        if record.success[-1]:
            break
    return record.trajectory(task, seed, depth, source)
