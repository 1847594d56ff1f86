"""ManiSkill observations -> the paper's named proprioception groups, camera images and the goal.

Works on whole trajectories (arrays with time first) from either layout:
ManiSkill 3  obs/agent/{qpos,qvel}, obs/extra/{tcp_pose, goal_pos, ...}, obs/sensor_data/<cam>/{rgb,depth}
ManiSkill 2  obs/agent/{qpos,qvel,base_pose}, obs/extra/{tcp_pose, goal_pos}, obs/image/<cam>/{rgb,depth}

Groups (Panda: 7 arm joints + 2 finger joints): joint_pos (7), gripper_pos (2), joint_vel (7), gripper_vel (2),
tcp_pos (3, metres, world frame), tcp_rot (4, quaternion wxyz), goal_pos (3), tcp_to_goal (3), then every
other agent/extra entry the task exposes (is_grasped, base_pose, object poses, ...) under its own name.
ManiSkill 2's soft-body tasks name their goal `target` (see task_goal) and Fill/Excavate's bucket arm has no
gripper joints: their gripper groups are absent.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..errors import SourceError

ARM_JOINTS = 7


def _flat(a: np.ndarray, n: int) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).reshape(n, -1)


def task_goal(extra: Mapping[str, np.ndarray], where: str = "") -> np.ndarray:
    """The goal as the task exposes it: obs/extra/goal_pos (ManiSkill 3, ManiSkill 2's rigid tasks) or
    obs/extra/target (ManiSkill 2's soft-body tasks: Fill-v0 the beaker's xy, Hang-v0 the rod's pose,
    Excavate-v0 the amount to lift)."""
    for key in ("goal_pos", "target"):
        if key in extra:
            return np.asarray(extra[key], np.float32)
    raise SourceError(f"{where}: observation has no 'goal_pos' or 'target' and dpr knows no goal for this task (its "
                      "camera observations carry none; dpr_data.maniskill.rollout.GOALS lists the tasks it adds one for)")


def proprio_groups(agent: Mapping[str, np.ndarray], extra: Mapping[str, np.ndarray], goal: np.ndarray | None,
                   where: str = "") -> dict[str, np.ndarray]:
    """Named (T, d) float32 groups, in a fixed order. `goal` (T, 3) positions, or None for the observation's own
    goal (task_goal): a goal_pos, or a soft-body task's target, whose position part (xy, xyz, or a pose's
    position, with the pose's quaternion as goal_rot) gives goal_pos and tcp_to_goal, and which is kept whole as
    `target` otherwise. Groups of width 0 (a bucket arm's gripper joints) are left out."""
    for name, src in (("qpos", agent), ("qvel", agent), ("tcp_pose", extra)):
        if name not in src:
            raise SourceError(f"{where}: observation has no '{name}'")
    qpos, qvel, tcp = (np.asarray(x, np.float32) for x in (agent["qpos"], agent["qvel"], extra["tcp_pose"]))
    n = len(qpos)
    positional = goal is not None or "goal_pos" in extra
    goal = _flat(goal if goal is not None else task_goal(extra, where), n)
    d = goal.shape[1]
    groups = {
        "joint_pos": qpos[:, :ARM_JOINTS], "gripper_pos": qpos[:, ARM_JOINTS:],
        "joint_vel": qvel[:, :ARM_JOINTS], "gripper_vel": qvel[:, ARM_JOINTS:],
        "tcp_pos": tcp[:, :3], "tcp_rot": tcp[:, 3:7],
    }
    if positional or d in (2, 3, 7):
        k = 3 if positional else min(d, 3)
        groups.update(goal_pos=goal[:, :k], tcp_to_goal=goal[:, :k] - tcp[:, :k])
        if not positional and d == 7:
            groups["goal_rot"] = goal[:, 3:7]
    else:
        groups["target"] = goal
    for src, skip in ((agent, {"qpos", "qvel"}), (extra, {"tcp_pose", "goal_pos", "target"})):
        for k in sorted(src):
            if k not in skip and k not in groups:
                groups[k] = _flat(src[k], n)
    for k, v in groups.items():
        if len(v) != n:
            raise SourceError(f"{where}: '{k}' has {len(v)} steps, qpos has {n}")
    return {k: np.ascontiguousarray(v) for k, v in groups.items() if v.shape[1] > 0}


def group_slices(groups: Mapping[str, np.ndarray]) -> list[dict]:
    """[{name, start, stop}] into the flat proprio vector."""
    out, start = [], 0
    for k, v in groups.items():
        out.append({"name": k, "start": start, "stop": start + v.shape[1]})
        start += v.shape[1]
    return out


def flatten(groups: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.concatenate(list(groups.values()), axis=1).astype(np.float32)


def camera_images(cameras: Mapping[str, Mapping[str, np.ndarray]], depth: bool, where: str = ""):
    """{cam: (T,H,W,3) uint8} and, if asked and present, {cam: (T,H,W) uint16 millimetres}."""
    rgb, dep = {}, {}
    for cam in sorted(cameras):
        d = cameras[cam]
        if "rgb" not in d:
            raise SourceError(f"{where}: camera '{cam}' has no rgb")
        img = np.asarray(d["rgb"])
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
            raise SourceError(f"{where}: camera '{cam}' rgb is {img.dtype} {img.shape}, expected (T,H,W,3) uint8")
        rgb[cam] = img
        if depth and "depth" in d:
            dep[cam] = np.asarray(d["depth"]).reshape(img.shape[:3]).astype(np.uint16)  # ManiSkill: millimetres
    return rgb, dep
