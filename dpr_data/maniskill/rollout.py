"""Rollouts that render as they go: joint-position actions replayed in the recording env, converted on the
fly to the target control mode (as ManiSkill's replay tool does), with every observation kept.

The recording env is the rollout that produces the trajectory: its images, proprioception and the
converted actions all come from that one pass, never from a second replay.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

from .observations import camera_images, proprio_groups
from .runtime import make_env
from .trajectory import Trajectory

ROBOT = "panda_wristcam"  # panda plus a hand camera: two views for every Panda task


def to_numpy(x):
    """ManiSkill's batched torch observation -> numpy, batch dimension of 1 removed."""
    if isinstance(x, dict):
        return {k: to_numpy(v) for k, v in x.items()}
    a = x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)
    return a[0] if a.ndim >= 1 and a.shape[0] == 1 else a


def torch_like(a: np.ndarray, like):
    """`a` as the kind of action `like` was (a batched torch tensor on its device, or numpy)."""
    if hasattr(like, "cpu"):
        import torch

        return torch.as_tensor(a, device=like.device, dtype=like.dtype).reshape(like.shape)
    return a.reshape(np.shape(like))


def _goal_stack_cube(env) -> np.ndarray:
    # StackCube's goal: where cube A must rest, on top of cube B (ManiSkill's success test uses this).
    half = float(np.asarray(to_numpy(env.cube_half_size)).reshape(-1)[0])  # a CUDA tensor on the GPU backend
    return to_numpy(env.cubeB.pose.p) + np.array([0.0, 0.0, 2 * half], np.float32)


def _goal_region(env) -> np.ndarray:
    # PushCube / PullCube: the target disc's centre, which ManiSkill's obs give as goal_pos in state modes only
    return to_numpy(env.goal_region.pose.p)


def _goal_peg(env) -> np.ndarray:
    # PegInsertionSide: where the peg must be (ManiSkill's goal_pose: the hole, offset by the peg's head)
    return to_numpy(env.goal_pose.p)


# Tasks whose camera-mode observations carry no goal_pos: the goal as their success test uses it. The motion planner's
# other tasks (LiftPegUpright, StackPyramid, PlugCharger, PlaceSphere, PullCubeTool) have none yet.
GOALS: dict[str, Callable] = {"StackCube-v1": _goal_stack_cube, "PushCube-v1": _goal_region,
                              "PullCube-v1": _goal_region, "PegInsertionSide-v1": _goal_peg}


@dataclass(frozen=True)
class ActionNoise:
    """DART-style noise on the arm's part of each action: AR(1) Gaussian, stationary std `std`, step-to-step
    correlation `rho`, in normalised action units; the stepped action is clipped to [-1, 1]. Seeded by the episode
    seed, so a trajectory depends on its seed alone."""

    std: float
    rho: float = 0.0

    def generator(self, seed: int | None) -> np.random.Generator:
        return np.random.default_rng([0xDA27, 0 if seed is None else seed])


def arm_slice(env) -> slice:
    """Where the arm's dims are in the env's action (ManiSkill's combined controller), all of it if it names none."""
    mapping = getattr(env.unwrapped.agent.controller, "action_mapping", {})
    if "arm" in mapping:
        return slice(*mapping["arm"])
    return slice(None)


class StepRecorder(gym.Wrapper):
    """Keeps every observation (numpy), action, reward, success and done, and the task goal at each step.

    With `noise`, each step's action is perturbed before the env steps it (the recorded action stays the one asked
    for; `executed` keeps what was stepped)."""

    def __init__(self, env, goal_fn: Callable | None = None, noise: ActionNoise | None = None):
        super().__init__(env)
        self.goal_fn = goal_fn
        self.noise = noise if noise is not None and noise.std > 0 else None

    def _goal(self):
        return None if self.goal_fn is None else self.goal_fn(self.env.unwrapped)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.obs, self.goals, self.actions, self.rewards, self.success, self.done = [to_numpy(obs)], [self._goal()], [], [], [], []
        self.executed: list[np.ndarray] = []
        if self.noise is not None:
            self._rng, self._eps, self._arm = self.noise.generator(kwargs.get("seed")), None, arm_slice(self.env)
        return obs, info

    def _perturb(self, action: np.ndarray) -> np.ndarray:
        n = self.noise
        fresh = self._rng.normal(0.0, n.std, size=action[self._arm].shape)
        self._eps = fresh if self._eps is None else n.rho * self._eps + np.sqrt(1 - n.rho ** 2) * fresh
        out = action.copy()
        out[self._arm] = np.clip(out[self._arm] + self._eps, -1.0, 1.0)
        return out.astype(np.float32)

    def step(self, action):
        asked = to_numpy(action).astype(np.float32).reshape(-1)
        if self.noise is not None:
            stepped = self._perturb(asked)
            self.executed.append(stepped)
            action = torch_like(stepped, action)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.actions.append(asked)
        self.obs.append(to_numpy(obs))
        self.goals.append(self._goal())
        self.rewards.append(float(to_numpy(reward)))
        self.success.append(bool(to_numpy(info.get("success", False))))
        self.done.append(bool(to_numpy(terminated)) or bool(to_numpy(truncated)))
        return obs, reward, terminated, truncated, info

    def trajectory(self, task: str, seed: int | None, depth: bool, source: str) -> Trajectory:
        obs = self.obs[:-1]
        stack = lambda d: {k: np.stack([o[k] for o in d]) for k in d[0]}  # noqa: E731
        agent = stack([o["agent"] for o in obs])
        extra = stack([o["extra"] for o in obs])
        cams = {c: stack([o["sensor_data"][c] for o in obs]) for c in obs[0].get("sensor_data", {})}  # none: state only
        goal = None if self.goals[0] is None else np.stack(self.goals[:-1]).astype(np.float32)
        groups = proprio_groups(agent, extra, goal, where=source)
        rgb, dep = camera_images(cams, depth, where=source)
        done = np.array(self.done)
        done[-1] = True
        return Trajectory(task=task, seed=seed, images=rgb, depths=dep, proprio=groups, goal=groups["goal_pos"],
                          actions=np.stack(self.actions), rewards=np.array(self.rewards, np.float32),
                          success=np.array(self.success), done=done, source=source,
                          executed_actions=np.stack(self.executed) if self.executed else None)


def recording_obs(image_size: int, depth: bool, shader: str, cameras: bool = True) -> dict:
    """The recording env's observation options: both cameras (rgb or rgbd), or the state alone (no renderer)."""
    if not cameras:
        return {"obs_mode": "state_dict"}
    return {"obs_mode": "rgbd" if depth else "rgb",
            "sensor_configs": dict(width=image_size, height=image_size, shader_pack=shader)}


@dataclass
class RenderEnvs:
    """The envs a worker keeps: a state-only one in pd_joint_pos (planning, and the conversion's reference)
    and the recording one (target control mode, cameras)."""

    task: str
    joint: gym.Env
    record: StepRecorder
    control_mode: str
    depth: bool

    @classmethod
    def create(cls, task: str, control_mode: str, image_size: int, depth: bool, max_episode_steps: int,
               wrap_joint: Callable = lambda e: e, shader: str = "minimal", cameras: bool = True,
               noise: ActionNoise | None = None) -> RenderEnvs:
        common = dict(robot_uids=ROBOT, max_episode_steps=max_episode_steps)
        joint = wrap_joint(make_env(task, obs_mode="none", control_mode="pd_joint_pos", **common))
        rec = make_env(task, control_mode=control_mode, **recording_obs(image_size, depth, shader, cameras), **common)
        return cls(task, joint, StepRecorder(rec, GOALS.get(task), noise), control_mode, depth)

    def render_joint_actions(self, joint_actions: np.ndarray, seed: int, source: str) -> Trajectory:
        """Replay pd_joint_pos actions from `seed` in the recording env, converted to its control mode.

        Both scenes are rebuilt first (see experts/motion_planning.py): a rollout then depends only on its
        seed and actions, never on the episodes the process ran before."""
        self.joint.reset(seed=seed, options={"reconfigure": True})
        self.record.reset(seed=seed, options={"reconfigure": True})
        if self.control_mode == "pd_joint_pos":
            for a in joint_actions:
                self.record.step(a)
        else:
            from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

            from_pd_joint_pos(self.control_mode, joint_actions, self.joint, self.record)
        return self.record.trajectory(self.task, seed, self.depth, source)

    def close(self) -> None:
        self.joint.close()
        self.record.close()
