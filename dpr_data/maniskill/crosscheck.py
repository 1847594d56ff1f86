"""What a trajectory file's .json claims, checked against its .h5 and, for ManiSkill 3 tasks, the simulator.

A .json beside the wrong .h5 (both are called trajectory.*, and a replay writes a new pair next to the old) would
otherwise convert with wrong labels: the control mode, the observation mode, the task. Checked before anything
is written:
- episode ids: every id the json lists is a traj_N group, ids are unique, and the h5 has no group the json omits;
- lengths: each episode's elapsed_steps equals its number of actions;
- observation mode: obs_mode "none" means no observations in the h5, any other mode means there are some, and a
  camera mode (rgb, rgbd, depth, sensor_data) means camera images;
- action dimension: one width for the whole file, equal to the action space of the json's control mode and robot
  (from the simulator for ManiSkill 3 tasks, else from the control mode's name and the robot's joint count);
- the task (ManiSkill 3): the h5's env_states actors and articulation, and its obs/agent and obs/extra entries
  and widths, are those of env_id's simulator.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import h5py
import numpy as np

from ..errors import SourceError
from .observations import ARM_JOINTS

log = logging.getLogger(__name__)

CAMERA_MODES = ("rgb", "depth", "sensor_data", "segmentation", "albedo", "normal")


@dataclass(frozen=True)
class SimLayout:
    """What the simulator says a file of this task, control mode and robot holds."""

    action_dim: int
    agent: dict[str, int]  # entry -> width
    extra: dict[str, int]  # entry -> width, in state_dict mode (a superset of the other modes' entries)
    actors: set[str]
    articulations: set[str]
    starts: dict[int, dict[str, np.ndarray]]  # seed -> the state a reset from it gives ("actors/cube": (13,), ...)


def episode_seed(ep: dict) -> int | None:
    """An episode's reset seed as ManiSkill's json records it (episode_seed, or reset_kwargs.seed), or None."""
    s = ep.get("episode_seed", (ep.get("reset_kwargs") or {}).get("seed"))
    return None if s is None else int(np.asarray(s).reshape(-1)[0])


def _width(shape: tuple) -> int:
    """Values per step of an array with time (or the batch) first."""
    return int(np.prod(shape[1:])) if len(shape) else 1


def _widths(tree, prefix: str = "") -> dict[str, int]:
    """Entry -> width of a (batched) observation dict; nested dicts (a target controller's state) by path."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_widths(v, f"{prefix}{k}/"))
        elif hasattr(v, "shape"):
            out[f"{prefix}{k}"] = _width(tuple(v.shape))
    return out


@lru_cache(maxsize=32)
def sim_layout(task: str, control_mode: str, robot: str | None, seed: int = 0,
               seeds: tuple[int, ...] = ()) -> SimLayout | None:
    """The simulator's layout, or None where this ManiSkill cannot make the task (a ManiSkill 2 id, missing assets),
    with the state a reset from each of `seeds` gives (7 ms a reset). Cached: the env is made once per process for
    each (task, control mode, robot, seeds)."""
    from .runtime import SimulatorError, check_task, make_env

    try:
        check_task(task)
    except SimulatorError:
        return None
    kw = dict(obs_mode="state_dict", control_mode=control_mode)
    if robot:
        kw["robot_uids"] = robot
    env = make_env(task, **kw)
    try:
        obs, _ = env.reset(seed=seed)  # the file's first episode's seed: a task whose actors vary by episode (YCB)
        state = env.unwrapped.get_state_dict()
        tree = {k: _widths(obs[k]) for k in ("agent", "extra")}
        starts = {}
        for s in seeds:
            env.reset(seed=s)
            st = env.unwrapped.get_state_dict()
            starts[s] = {f"{kind}/{name}": np.asarray(v, np.float64).reshape(-1)
                         for kind in ("actors", "articulations") for name, v in st.get(kind, {}).items()}
        return SimLayout(action_dim=int(np.prod(env.action_space.shape)), agent=tree["agent"], extra=tree["extra"],
                         actors=set(state.get("actors", {})), articulations=set(state.get("articulations", {})),
                         starts=starts)
    finally:
        env.close()


def action_dim_from_name(control_mode: str, qpos_width: int) -> int | None:
    """The action width of a Panda-family arm (7 joints, with or without 2 gripper fingers) in `control_mode`,
    from the mode's name; None for a robot or mode this rule does not know."""
    if qpos_width not in (ARM_JOINTS, ARM_JOINTS + 2):
        return None
    gripper = int(qpos_width > ARM_JOINTS)
    mode = control_mode.removeprefix("pd_")
    if mode.startswith("joint"):
        return ARM_JOINTS * (2 if mode.endswith("pos_vel") else 1) + gripper
    if mode in ("ee_delta_pos", "ee_target_delta_pos"):
        return 3 + gripper
    if mode in ("ee_delta_pose", "ee_target_delta_pose", "ee_pose"):
        return 6 + gripper
    return None


def check_file(h5: h5py.File, env_info: dict, episodes: list[dict], path: Path, observed: bool, whole_file: bool,
               simulator: bool = True) -> None:
    """One SourceError line if the json (`env_info`, `episodes`) does not describe the h5 at `path`.
    `whole_file`: every episode of the json is converted (not --count), so the h5 must have no others."""
    js = path.with_suffix(".json")
    ids = [int(ep["episode_id"]) for ep in episodes]
    dup = sorted(i for i, n in Counter(ids).items() if n > 1)
    if dup:
        raise SourceError(f"{js}: lists episode {dup[0]} more than once")
    if whole_file:
        extra = sorted(set(h5) - {f"traj_{i}" for i in ids}, key=lambda k: (len(k), k))
        if extra:
            raise SourceError(f"{js}: lists {len(ids)} episodes, but {path} also has {extra[0]} "
                              f"({len(extra)} group(s) the json does not describe)")
    kwargs = env_info.get("env_kwargs") or {}
    obs_mode = kwargs.get("obs_mode")
    dims = set()
    for ep in episodes:
        g = h5[f"traj_{ep['episode_id']}"]
        where = f"{path}:traj_{ep['episode_id']}"
        if "actions" not in g:
            raise SourceError(f"{where}: missing 'actions'")
        shape = g["actions"].shape
        if len(shape) != 2:
            raise SourceError(f"{where}: actions have shape {shape}, expected (steps, action_dim)")
        steps = ep.get("elapsed_steps")
        if isinstance(steps, int) and steps != shape[0]:
            raise SourceError(f"{js}: says traj_{ep['episode_id']} has {steps} steps, {path} has {shape[0]} actions")
        dims.add(shape[1])
    if len(dims) > 1:
        raise SourceError(f"{path}: trajectories have different action widths {sorted(dims)}")
    first_id = episodes[0]["episode_id"]
    first = h5[f"traj_{first_id}"]
    if observed and not isinstance(first["obs"], h5py.Group):
        raise SourceError(f"{path}:traj_{first_id}: obs is one flat array (obs_mode state); convert-demos needs the "
                          "camera observations of an rgb/rgbd file (replay with ManiSkill's tool: -o rgb)")
    if obs_mode is not None:
        if obs_mode == "none" and observed:
            raise SourceError(f"{js}: says obs_mode 'none', but {path}:traj_{first_id} has observations "
                              "(is this json another file's?)")
        if obs_mode != "none" and not observed:
            raise SourceError(f"{js}: says obs_mode {obs_mode!r}, but {path}:traj_{first_id} has no observations")
        cams = observed and ("sensor_data" in first["obs"] or "image" in first["obs"])
        if any(m in obs_mode for m in CAMERA_MODES) and observed and not cams:
            raise SourceError(f"{js}: says obs_mode {obs_mode!r}, but {path}:traj_{first_id} has no camera images")
    control_mode = kwargs.get("control_mode") or episodes[0].get("control_mode")
    if not control_mode:
        return
    (dim,) = dims
    task, robot = env_info.get("env_id"), kwargs.get("robot_uids")
    seed = episode_seed(episodes[0]) or 0
    seeds = tuple(sorted({s for s in map(episode_seed, episodes) if s is not None}))
    layout = sim_layout(task, control_mode, robot if isinstance(robot, str) else None, seed, seeds) if simulator else None
    who = f"{task}'s {robot or 'default robot'}"
    if layout is None:
        log.warning("%s: episode seeds not checked against the h5's first states (%s)", path,
                    "no simulator check asked for" if not simulator else f"this ManiSkill cannot make {task}")
        qpos = first["obs/agent/qpos"].shape if observed and "agent/qpos" in first["obs"] else None
        expected = action_dim_from_name(control_mode, qpos[1]) if qpos and len(qpos) == 2 else None
        if expected is not None and expected != dim:
            raise SourceError(f"{js}: says control mode {control_mode}, whose actions are {expected}-D for a "
                              f"{qpos[1]}-joint Panda, but {path} has {dim}-D actions")
        return
    if layout.action_dim != dim:
        raise SourceError(f"{js}: says control mode {control_mode}, whose actions are {layout.action_dim}-D for "
                          f"{who}, but {path} has {dim}-D actions")
    states = first.get("env_states")
    if isinstance(states, h5py.Group):
        for kind, names in (("actors", layout.actors), ("articulations", layout.articulations)):
            got = set(states[kind]) if kind in states else set()
            if got and got != names:
                raise SourceError(f"{js}: says env {task} ({who}), whose {kind} are {sorted(names)}, but "
                                  f"{path}:traj_{first_id} records {sorted(got)}")
        _check_seeds(h5, episodes, layout, path)  # the right env: now each episode's start
        _check_replay(h5, episodes[0], task, control_mode, robot if isinstance(robot, str) else None, path)
    else:
        log.warning("%s: episode seeds not checked (it records no env_states to check them against)", path)
    if observed:
        for part in ("agent", "extra"):
            if part not in first["obs"]:
                continue
            sim = getattr(layout, part)
            entries: dict[str, h5py.Dataset] = {}
            first["obs"][part].visititems(lambda n, o: entries.setdefault(n, o) if isinstance(o, h5py.Dataset) else None)
            for name, d in entries.items():
                if name not in sim:
                    raise SourceError(f"{js}: says env {task}, which has no obs/{part}/{name}, but "
                                      f"{path}:traj_{first_id} has one")
                if _width(d.shape) != sim[name]:
                    raise SourceError(f"{js}: says env {task} ({who}), whose obs/{part}/{name} is {sim[name]} wide, "
                                      f"but {path}:traj_{first_id} has width {_width(d.shape)}")


REPLAY_STEPS = 5
# Measured on ManiSkill's PickCube-v1 pd_ee_delta_pose replay: its own mode reproduces the recorded states to 2e-6
# over 8 steps; pd_ee_target_delta_pose, of the same width, is 5e-3 off at step 3 and 0.17 at step 8; pd_ee_pose 12.
REPLAY_ATOL = 1e-3


def _check_replay(h5: h5py.File, ep: dict, task: str, control_mode: str, robot: str | None, path: Path) -> None:
    """The first episode's first REPLAY_STEPS actions, stepped from its seed's reset under the json's control mode,
    give its recorded env states: a json naming another mode of the same action width (pd_ee_target_delta_pose for
    pd_ee_delta_pose) would convert every action under the wrong name. About 0.5 s a file (one env made)."""
    from .runtime import make_env

    seed = episode_seed(ep)
    g = h5[f"traj_{ep['episode_id']}"]
    states, actions = g.get("env_states"), g.get("actions")
    if seed is None or not isinstance(states, h5py.Group) or not isinstance(actions, h5py.Dataset):
        return
    recorded = {f"{kind}/{name}": states[kind][name] for kind in ("actors", "articulations") if kind in states
                for name in states[kind] if isinstance(states[kind][name], h5py.Dataset)}
    n = min(REPLAY_STEPS, len(actions), *(len(d) - 1 for d in recorded.values()))
    if n < 1:
        return
    kw = dict(obs_mode="state_dict", control_mode=control_mode)
    if robot:
        kw["robot_uids"] = robot
    env = make_env(task, **kw)
    try:
        env.reset(seed=seed)
        for t in range(n):
            env.step(np.asarray(actions[t], np.float32))
            now = env.unwrapped.get_state_dict()
            for name, d in recorded.items():
                kind, actor = name.split("/", 1)
                if actor not in now.get(kind, {}):
                    continue
                got = np.asarray(now[kind][actor], np.float64).reshape(-1)
                want = np.asarray(d[t + 1], np.float64).reshape(-1)
                err = float(np.abs(got - want).max()) if got.shape == want.shape else float("inf")
                if not err <= REPLAY_ATOL:
                    raise SourceError(f"{path.with_suffix('.json')}: says control mode {control_mode}, but "
                                      f"{path}:traj_{ep['episode_id']}'s actions replayed under it do not give its "
                                      f"recorded states ({name} is {err:.2g} off after step {t + 1}; is it another "
                                      "control mode of the same action width?)")
    finally:
        env.close()


SEED_ATOL = 1e-5  # a reset from the recorded seed gives the recorded first state exactly on the CPU (measured: 0)


def _check_seeds(h5: h5py.File, episodes: list[dict], layout: SimLayout, path: Path) -> None:
    """Each episode's first recorded env state is the one a reset from the seed its json gives: a json whose seeds
    were exchanged or shifted would convert each trajectory under another episode's seed (its goal, its replay)."""
    for ep in episodes:
        s = episode_seed(ep)
        g = h5[f"traj_{ep['episode_id']}"]
        states = g.get("env_states")
        if s is None or s not in layout.starts or not isinstance(states, h5py.Group):
            continue
        for name, want in layout.starts[s].items():
            if name not in states:
                continue
            rec = np.asarray(states[name][0], np.float64).reshape(-1)
            if rec.shape != want.shape or not np.allclose(rec, want, rtol=0, atol=SEED_ATOL):
                raise SourceError(f"{path.with_suffix('.json')}: says traj_{ep['episode_id']} starts from seed {s}, but "
                                  f"{path}:traj_{ep['episode_id']}'s first state ({name}) is not what a reset from seed "
                                  f"{s} gives (are the episodes' seeds exchanged, or is this json another file's?)")

