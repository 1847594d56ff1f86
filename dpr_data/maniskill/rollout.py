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


def _goal_stack_cube(env) -> np.ndarray:
    # StackCube's goal: where cube A must rest, on top of cube B (ManiSkill's success test uses this).
    half = float(np.asarray(to_numpy(env.cube_half_size)).reshape(-1)[0])  # a CUDA tensor on the GPU backend
    return to_numpy(env.cubeB.pose.p) + np.array([0.0, 0.0, 2 * half], np.float32)


GOALS: dict[str, Callable] = {"StackCube-v1": _goal_stack_cube}


class StepRecorder(gym.Wrapper):
    """Keeps every observation (numpy), action, reward, success and done, and the task goal at each step."""

    def __init__(self, env, goal_fn: Callable | None = None):
        super().__init__(env)
        self.goal_fn = goal_fn

    def _goal(self):
        return None if self.goal_fn is None else self.goal_fn(self.env.unwrapped)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.obs, self.goals, self.actions, self.rewards, self.success, self.done = [to_numpy(obs)], [self._goal()], [], [], [], []
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.actions.append(to_numpy(action).astype(np.float32).reshape(-1))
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
                          success=np.array(self.success), done=done, source=source)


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
               wrap_joint: Callable = lambda e: e, shader: str = "minimal", cameras: bool = True) -> RenderEnvs:
        common = dict(robot_uids=ROBOT, max_episode_steps=max_episode_steps)
        joint = wrap_joint(make_env(task, obs_mode="none", control_mode="pd_joint_pos", **common))
        rec = make_env(task, control_mode=control_mode, **recording_obs(image_size, depth, shader, cameras), **common)
        return cls(task, joint, StepRecorder(rec, GOALS.get(task)), control_mode, depth)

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
