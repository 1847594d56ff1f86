"""Simulator setup: the CPU Vulkan driver, the asset folder, no interactive download prompts.

Call `prepare()` before importing mani_skill. ManiSkill 3 renders on the CPU only through Mesa >= 25's
lavapipe (`make setup` installs it); its asset-download prompt would block a batch job, so it is turned
off and a task whose assets are missing fails with one line naming the command that downloads them.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import ConfigError, DprDataError

LAVAPIPE_ICD = Path("/usr/share/vulkan/icd.d/lvp_icd.json")
NVIDIA_ICDS = (Path("/usr/share/vulkan/icd.d/nvidia_icd.json"), Path("/etc/vulkan/icd.d/nvidia_icd.json"))


class SimulatorError(DprDataError):
    """The simulator cannot run a task here (driver, assets, unknown task)."""


def data_dir() -> Path:
    """The project's data folder: $DPR_DATA_DIR, else ~/.cache/dpr."""
    return Path(os.environ.get("DPR_DATA_DIR", Path.home() / ".cache" / "dpr"))


def prepare() -> None:
    """Set the environment ManiSkill reads at import: asset dir, no prompts, lavapipe unless a GPU driver exists."""
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    os.environ.setdefault("MS_ASSET_DIR", str(data_dir() / "maniskill"))
    if not any(p.exists() for p in NVIDIA_ICDS) and LAVAPIPE_ICD.exists():
        os.environ.setdefault("VK_ICD_FILENAMES", str(LAVAPIPE_ICD))


def check_task(task: str) -> None:
    """One clear line if the task is unknown or its assets are missing (never a download prompt)."""
    prepare()
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils.assets.data import is_data_source_downloaded
    from mani_skill.utils.registration import REGISTERED_ENVS

    if task not in REGISTERED_ENVS:
        raise SimulatorError(f"unknown ManiSkill task {task!r} (ManiSkill 3 tasks end in -v1, e.g. PickCube-v1)")
    for asset in REGISTERED_ENVS[task].asset_download_ids or []:
        if not is_data_source_downloaded(asset):
            raise SimulatorError(
                f"{task} needs ManiSkill's '{asset}' assets, missing from {os.environ['MS_ASSET_DIR']}: download "
                f"them with `MS_ASSET_DIR={os.environ['MS_ASSET_DIR']} python -m mani_skill.utils.download_asset {asset}`"
            )


def check_action_size(env, action_dim: int, where: str) -> None:
    """One line (SimulatorError) unless the env (single or batched, gymnasium or ManiSkill) takes `action_dim`-D actions:
    checked before a rollout, so a policy of another control mode or robot fails up front, not 30 frames deep."""
    import numpy as np

    space = getattr(env.unwrapped, "single_action_space", None) or getattr(env, "single_action_space", None) \
        or env.action_space
    got = int(np.prod(space.shape))
    if got != int(action_dim):
        raise SimulatorError(f"{where}: the policy outputs {action_dim}-D actions, but the env takes {got}-D actions "
                            "(another control mode or robot?)")


def make_env(task: str, **kwargs):
    """gym.make on the CPU backend, with SAPIEN's driver failure turned into one clear line."""
    check_task(task)
    import logging

    import gymnasium as gym
    from mani_skill.utils.logging_utils import logger  # named "mani_skill " (sic)

    # "panda_wristcam is not in the task's list of supported robots" (it is a Panda) and "sapien_cuda not found,
    # falling back to cpu" (expected here) on every env: not worth a user's attention
    logger.setLevel(logging.ERROR)
    kwargs.setdefault("sim_backend", "physx_cpu")
    try:
        env = gym.make(task, **kwargs)
    except RuntimeError as e:
        if "physical device" in str(e) or "Vulkan" in str(e):
            raise SimulatorError(f"{task}: no usable Vulkan device ({e}); `make setup` installs Mesa 25 lavapipe") from None
        raise
    except (AssertionError, KeyError) as e:  # ManiSkill asserts on an unknown control mode or shader pack
        opts = {k: kwargs[k] for k in ("control_mode", "robot_uids", "sensor_configs") if k in kwargs}
        raise ConfigError(f"{task}: ManiSkill refused {opts}: {e or type(e).__name__} "
                          f"(check --control-mode and --shader)") from None
    keep_renderer(env)
    return env


_RENDERERS: dict[str, object] = {}  # render device -> an empty render system, kept for the process's life


def keep_renderer(env) -> None:
    """Keep SAPIEN's renderer for the life of the process. SAPIEN frees it, and with it the BRDF lookup table it
    computes for the first picture (10-20 s of lavapipe on a CPU), when a process's last env goes, so the next env
    computes it again: an in-process evaluation every N epochs, or a test after a test. One empty render system
    per render device holds it (`pipelines/diagnostics/bench_env_rebuild.py`); best effort: a device that cannot render is left
    alone. The renderer is then the process's for good: a child it forks must not build envs (the project's
    simulator workers come from the forkserver, dpr_data.engines.local, which never holds one)."""
    device = getattr(env.unwrapped, "_render_device", None)
    if device is None or str(device) in _RENDERERS:
        return
    try:
        import sapien
        from mani_skill.render.utils import can_render

        if can_render(device):
            _RENDERERS[str(device)] = sapien.render.RenderSystem(device)
    except Exception as e:  # noqa: BLE001 - only an optimisation: the env itself is built and works
        import logging

        logging.getLogger(__name__).debug("renderer not kept for %s: %s", device, e)
