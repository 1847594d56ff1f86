"""ManiSkill state envs for RL: N CPU processes of one env (gymnasium's AsyncVectorEnv over ManiSkill's
CPUGymWrapper), or one batch of GPU envs (ManiSkillVectorEnv, as ManiSkill 3's PPO baseline batches them),
behind one small interface of torch tensors on the training device.

Every episode ends at success (ManiSkill terminates on it) or at the horizon; envs reset themselves in the
same step and hand back the finished episode's last observation (`final_obs`) for bootstrapping.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from dpr_data import loaders
from dpr_data.loaders import DataError

ROBOT = "panda_wristcam"  # the robot collect-demos records with: the expert sees the same arm it will drive


def make_state_env(task: str, control_mode: str, max_episode_steps: int, robot: str | None = ROBOT, **kw):
    """One state env (CPU unless sim_backend says otherwise); simulator failures are one line (DataError)."""
    return loaders.make_state_env(task, control_mode, max_episode_steps, robot, **kw)


def state_obs(env) -> np.ndarray:
    """The flat `state` observation (N, D) of any ManiSkill 3 env, whatever its obs_mode: a recording env
    rendering cameras gives its state expert the observation it was trained on. (ManiSkill's tasks add object
    poses to the extra observations only when the obs_mode says 'state', so the mode is switched for the call.)"""
    u = env.unwrapped
    mode = u._obs_mode
    u._obs_mode = "state"
    try:
        obs = u.get_obs(u.get_info())
    finally:
        u._obs_mode = mode
    return obs.detach().cpu().numpy() if isinstance(obs, torch.Tensor) else np.asarray(obs)


@dataclass(frozen=True)
class DemoStarts:
    """Demo resets (Nair et al. 2018): a training episode starts with probability `share` from a demo
    transition's simulator state instead of the task's own initial state, and sees the observation the replay
    recorded there (a contact-based flag such as PickCube's is_grasped is only recomputed by the next physics
    step). Which transition: uniform over all of them, or (`reverse`: the reverse curriculum) the current start
    of a uniformly drawn demo, set by the training process (dpr_models.rl.curriculum)."""

    states: np.ndarray  # (K, S) float32: env.get_state() before each demo action
    obs: np.ndarray     # (K, D) float32: the state observation at the same moment
    first: np.ndarray   # (J,) int64: index of each demo's first transition (demos are contiguous, in order)
    share: float        # in (0, 1]
    reverse: bool = False
    horizon_ratio: float = 0.0  # > 0: a demo-started episode is cut (truncated) after max(horizon_min, ratio x the
    horizon_min: int = 0        # steps its demo took from there), as RFCL's dynamic time limits; 0: the task's horizon

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(np.append(self.first, len(self.states)))

    def draw(self, rng: np.random.Generator, pointers: np.ndarray | None) -> tuple[int, int]:
        """(demo, step) of a new demo start."""
        if self.reverse:
            j = int(rng.integers(len(self.first)))
            return j, int(pointers[j])
        i = int(rng.integers(len(self.states)))
        j = int(np.searchsorted(self.first, i, side="right") - 1)
        return j, i - int(self.first[j])


def _demo_start_wrapper():
    import gymnasium as gym

    class DemoStartWrapper(gym.Wrapper):
        """Over CPUGymWrapper: after each reset, maybe move the scene to a demo state (DemoStarts). The draws come
        from a generator seeded by the reset's seed (autoresets go on drawing from it): deterministic per seed.
        The reset's info says where the episode began (`demo`, `demo_step`; demo -1: the task's own start)."""

        def __init__(self, env, starts: DemoStarts):
            super().__init__(env)
            u = env.unwrapped
            task = u.spec.id if u.spec is not None else type(u).__name__
            if getattr(u, "reconfiguration_freq", 0):  # e.g. PickSingleYCB: another object at every reset
                raise DataError(f"--demo-resets: {task} rebuilds its scene at every reset (reconfiguration_freq "
                                f"{u.reconfiguration_freq}), so a demo's state does not fit another episode's objects")
            width = int(u.get_state().shape[-1])
            if starts.states.shape[1] != width:
                raise DataError(f"--demo-resets: the demos' simulator states are {starts.states.shape[1]}-D, {task}'s "
                                f"{width}-D (replayed with another robot or task?)")
            self.starts, self.rng = starts, np.random.default_rng(0)
            self.pointers = starts.lengths - 1 if starts.reverse else None
            self.limit = self.t = 0

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.t += 1
            if self.limit and self.t >= self.limit:
                truncated = True
            return obs, reward, terminated, truncated, info

        def set_pointers(self, pointers) -> None:
            self.pointers = np.asarray(pointers, np.int64)

        def reset(self, *, seed=None, options=None):
            obs, info = self.env.reset(seed=seed, options=options)
            if seed is not None:
                self.rng = np.random.default_rng([int(seed), 0xD3])
            info = {**info, "demo": -1, "demo_step": -1}
            self.limit = self.t = 0
            if self.rng.random() < self.starts.share:
                j, step = self.starts.draw(self.rng, self.pointers)
                i = int(self.starts.first[j]) + step
                self.env.unwrapped.set_state(torch.from_numpy(self.starts.states[i][None]))
                obs = self.starts.obs[i].copy()
                info.update(demo=j, demo_step=step)
                if self.starts.horizon_ratio > 0:
                    left = self.starts.lengths[j] - step
                    self.limit = max(self.starts.horizon_min, int(np.ceil(self.starts.horizon_ratio * left)))
            return obs, info

    return DemoStartWrapper


class _CpuFactory:
    """Picklable env constructor for the worker processes (one torch thread each: one process per core), run
    in the main process's environment of the moment the envs start."""

    def __init__(self, task: str, control_mode: str, max_episode_steps: int, robot: str | None,
                 starts: DemoStarts | None = None):
        self.args, self.starts = (task, control_mode, max_episode_steps, robot), starts
        self.environ, self.creator = dict(os.environ), os.getpid()

    def __call__(self):
        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        if os.getpid() != self.creator:  # gymnasium also builds one in the creating process, for its spaces:
            loaders.adopt_environment(self.environ)  # that one leaves the process as it was
            torch.set_num_threads(1)
        env = CPUGymWrapper(make_state_env(*self.args))
        if self.starts is None:
            return env
        try:
            return _demo_start_wrapper()(env, self.starts)
        except DataError:
            env.close()
            raise


@dataclass
class Step:
    obs: torch.Tensor          # (N, D) next observations (the new episode's first one where an episode ended)
    reward: torch.Tensor       # (N,)
    terminated: torch.Tensor   # (N,) bool: success (ManiSkill terminates on it)
    truncated: torch.Tensor    # (N,) bool: the horizon
    success: torch.Tensor      # (N,) bool
    final_obs: torch.Tensor    # (N, D): the last observation of an ended episode, else obs
    origin: np.ndarray | None = None  # (N, 2) int: (demo, step) the ended (else ongoing) episode began at; -1: the
                                      # task's own start (None: no demo resets)


class CpuEnvs:
    """`n` processes of one physx_cpu env each, forked by the project's forkserver (loaders.process_context:
    SAPIEN and torch start clean, the simulator imported there once)."""

    def __init__(self, task: str, control_mode: str, max_episode_steps: int, n: int, device: torch.device,
                 robot: str | None = ROBOT, starts: DemoStarts | None = None):
        from gymnasium.vector import AsyncVectorEnv, AutoresetMode

        loaders.check_task(task)  # one line for an unknown task or missing assets, before any process starts
        self.device, self.num_envs, self.starts = device, n, starts
        self._origin = np.full((n, 2), -1, np.int64)
        try:
            loaders.process_context((loaders.SIMULATOR, __name__))
            self.env = AsyncVectorEnv([_CpuFactory(task, control_mode, max_episode_steps, robot, starts)] * n,
                                      context="forkserver", autoreset_mode=AutoresetMode.SAME_STEP)
        except Exception as e:  # noqa: BLE001 - a worker that cannot build its env: its message, in one line
            raise DataError(f"{task}: an env process could not start ({type(e).__name__}: {e})".splitlines()[0]) from None
        self.obs_dim = int(self.env.single_observation_space.shape[0])
        self.act_dim = int(self.env.single_action_space.shape[0])

    def _t(self, x, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

    def _origins(self, info: dict, which: np.ndarray) -> None:
        if self.starts is not None and "demo" in info:
            for i in np.flatnonzero(which & info["_demo"]):
                self._origin[i] = (info["demo"][i], info["demo_step"][i])

    @property
    def origins(self) -> np.ndarray:
        """(N, 2): where each env's current episode (just begun where one ended) began; see Step.origin."""
        return self._origin.copy()

    def set_demo_pointers(self, pointers: np.ndarray) -> None:
        """The reverse curriculum's current start of each demo, for every env process."""
        self.env.call("set_pointers", np.asarray(pointers, np.int64))

    def reset(self, seeds: list[int], reconfigure: bool = False) -> torch.Tensor:
        obs, info = self.env.reset(seed=[int(s) for s in seeds], options={"reconfigure": True} if reconfigure else None)
        self._origins(info, np.ones(self.num_envs, bool))
        return self._t(obs)

    def step_async(self, actions: torch.Tensor) -> None:
        self.env.step_async(actions.detach().cpu().numpy().astype(np.float32))

    def step_wait(self) -> Step:
        obs, reward, term, trunc, info = self.env.step_wait()
        final = np.array(obs, copy=True)
        success = np.asarray(info.get("success", np.zeros(self.num_envs, bool)), bool).copy()
        origin = None if self.starts is None else self._origin.copy()  # where the step's episodes began
        if "final_obs" in info:
            for i in np.flatnonzero(info["_final_obs"]):
                final[i] = info["final_obs"][i]
                success[i] = bool(info["final_info"]["success"][i])
            self._origins(info, np.asarray(info["_final_obs"], bool))  # the new episodes'
        return Step(self._t(obs), self._t(reward), self._t(term, torch.bool), self._t(trunc, torch.bool),
                    self._t(success, torch.bool), self._t(final), origin)

    def step(self, actions: torch.Tensor) -> Step:
        self.step_async(actions)
        return self.step_wait()

    def close(self) -> None:
        self.env.close(terminate=True)


class GpuEnvs:
    """One batch of physx_cuda envs with partial resets (ManiSkillVectorEnv), tensors staying on the GPU."""

    def __init__(self, task: str, control_mode: str, max_episode_steps: int, n: int, device: torch.device,
                 robot: str | None = ROBOT):
        if not torch.cuda.is_available():
            raise ValueError("--sim-backend physx_cuda: no CUDA device is available on this machine")
        from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

        env = make_state_env(task, control_mode, max_episode_steps, robot, num_envs=n, sim_backend="physx_cuda")
        self.env = ManiSkillVectorEnv(env, n, auto_reset=True, ignore_terminations=False)
        self.device, self.num_envs = device, n
        self.obs_dim = int(self.env.single_observation_space.shape[0])
        self.act_dim = int(self.env.single_action_space.shape[0])
        self._actions = None

    def reset(self, seeds: list[int], reconfigure: bool = False) -> torch.Tensor:
        obs, _ = self.env.reset(seed=[int(s) for s in seeds], options={"reconfigure": True} if reconfigure else {})
        return obs.to(self.device).float()

    def step_async(self, actions: torch.Tensor) -> None:
        self._actions = actions

    def step_wait(self) -> Step:
        obs, reward, term, trunc, info = self.env.step(self._actions)
        success = info["success"].clone() if "success" in info else torch.zeros_like(term)
        final = obs.clone()
        if "final_observation" in info:
            done = info["_final_info"]
            final[done] = info["final_observation"][done]
            success[done] = info["final_info"]["success"][done]
        d = self.device
        return Step(obs.to(d).float(), reward.to(d).float(), term.to(d).bool(), trunc.to(d).bool(), success.to(d).bool(),
                    final.to(d).float())

    def step(self, actions: torch.Tensor) -> Step:
        self.step_async(actions)
        return self.step_wait()

    def close(self) -> None:
        self.env.close()


def make_envs(task: str, control_mode: str, max_episode_steps: int, n: int, sim_backend: str, device: torch.device,
              robot: str | None = ROBOT, starts: DemoStarts | None = None):
    """`starts`: demo resets for training envs (physx_cpu; RLConfig refuses them on physx_cuda)."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    if sim_backend == "physx_cuda":
        assert starts is None, "demo resets run on physx_cpu envs"
        return GpuEnvs(task, control_mode, max_episode_steps, n, device, robot)
    return CpuEnvs(task, control_mode, max_episode_steps, n, device, robot, starts)
