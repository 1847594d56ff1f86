"""convert-demos: ManiSkill trajectory files (.h5 + .json) to the same BC shards as collect-demos.

Layouts read, per trajectory `traj_N`:
- ManiSkill 3 with observations: obs/agent, obs/extra, obs/sensor_data/<cam>/{rgb,depth}
- ManiSkill 2 with observations: obs/agent, obs/extra, obs/image/<cam>/{rgb,depth} (the only source of the
  soft-body tasks Fill-v0, Hang-v0, Excavate-v0, as replayed by ManiSkill 2's own tool)
- no observations (ManiSkill 3 motion-planning files): the pd_joint_pos actions are replayed here from the
  episode seed, rendering as they go and converted to --control-mode.
Every trajectory of the file is kept (its success is recorded); trajectory ids are the file's episode ids.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from ..engines import UnitLost, engine_session, run_units, task_pool
from ..engines.local import SIMULATOR
from ..errors import OutputError, SourceError
from ..shards.manifest import Manifest, write_manifest
from ..shards.output_dir import begin_output, commit_output
from ..storage import as_path, identity, is_url, location, open_cached, storage_errors
from .config import ConvertDemosConfig
from .crosscheck import check_file, episode_seed
from .observations import camera_images, proprio_groups, task_goal
from .output import KIND, STAGING, StagedTrajectory, clear_task_output, load_staged, stage_trajectory, write_task_output
from .trajectory import Trajectory, check_finite_actions

log = logging.getLogger(__name__)


@contextmanager
def _reading(path: Path):
    """Errors of reading a damaged .h5 / .json (h5py's OSError on a bad chunk, a KeyError or TypeError from a
    value of the wrong shape or type) as one SourceError naming the file."""
    try:
        yield
    except (OSError, KeyError, TypeError, ValueError, AttributeError, RuntimeError, IndexError) as e:
        msg = (str(e).splitlines() or [""])[0]
        raise SourceError(f"{path}: damaged or not a ManiSkill trajectory file ({type(e).__name__}: {msg})") from None


def _read_group(g: h5py.Group) -> dict[str, np.ndarray]:
    return {k: v[()] for k, v in g.items() if isinstance(v, h5py.Dataset)}


def _need(g: h5py.Group, key: str, where: str):
    if key not in g:
        raise SourceError(f"{where}: missing '{key}'")
    return g[key]


def read_observed(g: h5py.Group, task: str, seed: int | None, depth: bool, where: str) -> Trajectory:
    """A trajectory that carries its observations (ManiSkill 2 or 3 layout)."""
    obs = _need(g, "obs", where)
    actions = np.asarray(_need(g, "actions", where)[()], dtype=np.float32)
    T = len(actions)
    cams_group = obs["sensor_data"] if "sensor_data" in obs else obs["image"] if "image" in obs else None
    if cams_group is None:
        raise SourceError(f"{where}: obs has neither sensor_data (ManiSkill 3) nor image (ManiSkill 2)")
    agent = _read_group(_need(obs, "agent", where))
    extra = _read_group(_need(obs, "extra", where))
    n_obs = len(agent.get("qpos", []))
    if n_obs != T + 1:
        raise SourceError(f"{where}: {n_obs} observations for {T} actions (expected {T + 1})")
    agent = {k: v[:T] for k, v in agent.items()}
    extra = {k: v[:T] for k, v in extra.items()}
    cams = {c: {k: v[:T] for k, v in _read_group(cams_group[c]).items()} for c in cams_group}
    groups = proprio_groups(agent, extra, None, where)
    rgb, dep = camera_images(cams, depth, where)
    if depth and set(dep) != set(rgb):
        raise SourceError(f"{where}: --depth asked for, but camera(s) {sorted(set(rgb) - set(dep))} have no depth")
    success = np.asarray(g["success"][()], bool) if "success" in g else np.zeros(T, bool)
    done = np.zeros(T, bool)
    for k in ("terminated", "truncated", "dones"):
        if k in g:
            done |= np.asarray(g[k][()], bool)
    done[-1] = True
    rewards = np.asarray(g["rewards"][()], np.float32) if "rewards" in g else np.full(T, np.nan, np.float32)
    goal = np.ascontiguousarray(task_goal(extra, where).reshape(T, -1))
    return Trajectory(task=task, seed=seed, images=rgb, depths=dep, proprio=groups, goal=goal,
                      actions=actions, rewards=rewards, success=success, done=done, source=where)


def _episodes(path: Path) -> tuple[dict, list[dict]]:
    js = path.with_suffix(".json")
    try:
        meta = json.loads(js.read_text())
    except FileNotFoundError:
        raise SourceError(f"{js}: missing (ManiSkill writes it beside the .h5)") from None
    except (OSError, ValueError) as e:
        raise SourceError(f"{js}: not readable JSON: {e}") from None
    if not isinstance(meta, dict) or "env_info" not in meta or "episodes" not in meta:
        raise SourceError(f"{js}: no env_info/episodes: not a ManiSkill trajectory json")
    for i, ep in enumerate(meta["episodes"]):
        if not isinstance(ep, dict) or not isinstance(ep.get("episode_id"), int):
            raise SourceError(f"{js}: episodes[{i}] has no integer episode_id")
    return meta["env_info"], meta["episodes"]


def convert_demos(cfg: ConvertDemosConfig) -> Manifest:
    with engine_session(cfg.engine, cfg.workers, cfg.ray_address):  # ready (Ray connected) before OUT is touched
        return _convert(cfg)


def _open_h5(path) -> h5py.File:
    """The trajectory file, local or on a store (read by cached ranges: HDF5 makes many small reads)."""
    try:
        with storage_errors(str(path), SourceError, "cannot read"):
            return h5py.File(open_cached(path) if is_url(path) else path, "r")
    except OSError as e:
        raise SourceError(f"{path}: not a readable HDF5 file: {e}") from None


def _file_key(path) -> tuple:
    """The open file's key in _WORKER: a file replaced since is opened again."""
    try:
        with storage_errors(str(path), SourceError, "cannot read"):
            return ("h5", str(path), *identity(path))
    except OSError as e:
        raise SourceError(f"{path}: cannot read ({e.strerror or e})") from None


def _convert(cfg: ConvertDemosConfig) -> Manifest:
    path = as_path(cfg.file, SourceError)  # a local file, or a URL (see dpr_data.storage)
    with storage_errors(str(path), SourceError, "cannot read"):
        if not path.is_file():
            raise SourceError(f"{path}: missing")
    with _reading(path):  # a damaged file raises anything from h5py or the json's values: one line
        env_info, episodes = _episodes(path)
        if cfg.count:
            episodes = episodes[: cfg.count]
        task = env_info.get("env_id")
        if not task:
            raise SourceError(f"{path.with_suffix('.json')}: env_info has no env_id")
        file_mode = env_info.get("env_kwargs", {}).get("control_mode") or (episodes[0].get("control_mode") if episodes else None)
    h5 = _open_h5(path)
    with h5:
        with _reading(path):
            missing = [f"traj_{ep['episode_id']}" for ep in episodes if f"traj_{ep['episode_id']}" not in h5]
            if missing:
                raise SourceError(f"{path}: the json lists {missing[0]}, the file has no such group")
            if not episodes:
                raise SourceError(f"{path}: no trajectories")
            first = h5[f"traj_{episodes[0]['episode_id']}"]
            observed = "obs" in first and len(first["obs"]) > 0  # motion-planning files have an empty obs group
            # bad input is refused before OUT is touched: a json that does not describe its h5, then each trajectory
            check_file(h5, env_info, episodes, path, observed, whole_file=not cfg.count)
            if not observed and file_mode != "pd_joint_pos":
                raise SourceError(f"{path}: has no observations and its actions are in {file_mode}; only pd_joint_pos "
                                  f"files (motion planning) are replayed here")
            control_mode = file_mode if observed else cfg.control_mode
            _preflight(h5, episodes, observed, task, cfg.depth, path)
        final = as_path(cfg.out, OutputError) / task  # a folder, or a URL published to when complete
        if observed:  # options for replayed files only: recorded as their defaults, so reruns and cards agree
            cfg = _without_replay_options(cfg, path)
        old, out = begin_output(final, KIND, cfg.output_config(), cfg.overwrite, clear_task_output)  # out: final or staging
        if old is not None and old.complete:
            commit_output(out, final, clear_task_output)  # a URL's publish finished if it was cut short
            return old
        write_manifest(out, Manifest(kind=KIND, config=cfg.output_config()))
        staging = out / STAGING
        staged = {int(ep["episode_id"]): load_staged(staging / f"traj-{int(ep['episode_id']):06d}.json")
                  for ep in episodes}
        todo = [ep for ep in episodes if staged[int(ep["episode_id"])] is None]
        bar = tqdm(total=len(episodes), initial=len(episodes) - len(todo), desc=f"convert {task}", unit="traj",
                   disable=not cfg.progress)
        with bar:
            for tid, st in _convert_units(cfg, h5, path, task, observed, todo, staging):
                staged[tid] = st
                bar.update()
    staged = [staged[int(ep["episode_id"])] for ep in episodes]
    layout = staged[0].layout
    from .rollout import ROBOT

    # the robot the observations came from (None: the task's default); evaluation rebuilds the same one
    robot = env_info.get("env_kwargs", {}).get("robot_uids") if observed else ROBOT
    manifest = Manifest(
        kind=KIND, config=cfg.output_config(), task=task, control_mode=control_mode, **layout,
        image_size=cfg.image_size if not observed else int(_image_side(staged[0])), depth=cfg.depth,
        # evaluation needs room for the demos' length (motion-planned ones run past ManiSkill's 50-step limit)
        max_episode_steps=max(env_info.get("max_episode_steps") or 0, cfg.max_episode_steps,
                              max(s.length for s in staged)),
        robot=robot, expert=f"file:{path.name}", attempts=len(staged), trajectories=len(staged), successes=sum(s.success for s in staged),
        success_rate=sum(s.success for s in staged) / len(staged),
        source=f"{location(path)} ({'observations from the file' if observed else 'replayed and rendered by dpr'})",
    )
    manifest = write_task_output(out, task, staged, cfg.seed, cfg.shard_max_samples, cfg.shard_max_bytes, manifest)
    shutil.rmtree(staging, ignore_errors=True)
    commit_output(out, final, clear_task_output)  # an --overwrite replaces the previous build only now
    return manifest


# --- one trajectory, in this process, a worker process or a Ray task ----------------------------------------

_WORKER: dict = {}  # this process's open trajectory file and replay envs, kept between the units of one run


def _convert_one(cfg: ConvertDemosConfig, path: str, task: str, observed: bool, ep: dict,
                 staging: Path) -> StagedTrajectory:
    """Read (or replay and render) one trajectory of the file and stage it."""
    tid = int(ep["episode_id"])
    where = f"{path}:traj_{tid}"
    key = _file_key(as_path(path))
    h5 = _WORKER.get(key)
    if h5 is None:
        _close_worker(keep_envs=True)
        h5 = _WORKER[key] = _open_h5(as_path(path))
    g = h5[f"traj_{tid}"]
    action_space = None
    if observed:
        traj = read_observed(g, task, episode_seed(ep), cfg.depth, where)
    else:
        env_key = (task, cfg.control_mode, cfg.image_size, cfg.depth, cfg.max_episode_steps)
        envs = _WORKER.get("envs") if _WORKER.get("envs_key") == env_key else None
        if envs is None:
            from .rollout import RenderEnvs

            if cfg.workers > 1:  # one process per core, as collect-demos' workers: lavapipe must not oversubscribe
                os.environ["LP_NUM_THREADS"] = "1"
            _close_envs()
            envs = _WORKER["envs"] = RenderEnvs.create(task, cfg.control_mode, cfg.image_size, cfg.depth,
                                                       cfg.max_episode_steps)
            _WORKER["envs_key"] = env_key
        action_space = envs.record.action_space
        actions = np.asarray(_need(g, "actions", where)[()], np.float32)
        traj = envs.render_joint_actions(actions, episode_seed(ep), source=where)
    return stage_trajectory(traj, tid, staging, f"traj-{tid:06d}", action_space, cfg.depth_codec)


def _close_envs() -> None:
    envs = _WORKER.pop("envs", None)
    _WORKER.pop("envs_key", None)
    if envs is not None:
        envs.close()


def _close_worker(keep_envs: bool = False) -> None:
    if not keep_envs:
        _close_envs()
    for k in [k for k in _WORKER if isinstance(k, tuple)]:
        _WORKER.pop(k).close()


def _convert_units(cfg: ConvertDemosConfig, h5: h5py.File, path: Path, task: str, observed: bool, todo: list[dict],
                   staging: Path) -> Iterator[tuple[int, StagedTrajectory]]:
    """(trajectory id, staged) as each finishes: here with one worker on the local engine (the file already open),
    else in worker processes or Ray tasks (each opens the file itself)."""
    if not todo:
        return
    if cfg.engine == "local" and cfg.workers <= 1:
        _close_worker()
        key = _file_key(path)
        _WORKER[key] = h5  # the caller's open handle
        try:
            for ep in todo:
                yield int(ep["episode_id"]), _convert_one(cfg, str(path), task, observed, ep, staging)
        finally:
            _WORKER.pop(key, None)  # the caller's handle: closed by the caller
            _close_worker()
        return
    with task_pool(cfg.engine, min(cfg.workers, len(todo)), address=cfg.ray_address,
                   preload=() if observed else (SIMULATOR,)) as pool:  # replayed: in the simulator
        for ep, f in run_units(pool, _convert_one, todo, lambda ep: (cfg, str(path), task, observed, ep, staging),
                               2 * pool.capacity):
            try:
                yield int(ep["episode_id"]), f.result()
            except UnitLost as e:  # its worker died on every retry: what is staged stays, a rerun resumes
                raise SourceError(f"{path}:traj_{ep['episode_id']}: {e}") from None


REPLAY_ONLY = ("image_size", "control_mode")  # what a file with observations keeps as it is


def _without_replay_options(cfg: ConvertDemosConfig, path) -> ConvertDemosConfig:
    """`cfg` with the options that only shape a replay (a file without observations) at their defaults, each one
    given otherwise named in a warning: a file's own observations are converted as they are."""
    defaults = {f.name: f.default for f in dataclasses.fields(ConvertDemosConfig) if f.name in REPLAY_ONLY}
    given = {k: getattr(cfg, k) for k in REPLAY_ONLY if getattr(cfg, k) != defaults[k]}
    for k, v in given.items():
        log.warning("--%s %s has no effect: %s holds observations, converted as they are", k.replace("_", "-"), v, path)
    return dataclasses.replace(cfg, **defaults) if given else cfg


def _preflight(h5: h5py.File, episodes: list[dict], observed: bool, task: str, depth: bool, path: Path) -> None:
    """Read every trajectory once (no encoding) so that missing keys, mismatched lengths and NaN actions are
    reported before the output folder is created, resumed or (with --overwrite) cleared."""
    for ep in episodes:
        where = f"{path}:traj_{ep['episode_id']}"
        g = h5[f"traj_{ep['episode_id']}"]
        if observed:
            read_observed(g, task, episode_seed(ep), depth, where)
        else:
            check_finite_actions(np.asarray(_need(g, "actions", where)[()], np.float32), where)


def _image_side(st: StagedTrajectory) -> int:
    from ..shards.decode import decode_member
    from ..shards.writer import iter_tar_samples

    _, members = next(iter_tar_samples(st.tar))
    cam = st.layout["cameras"][0]
    return int(decode_member("png", members[f"{cam}.png"]).shape[0])
