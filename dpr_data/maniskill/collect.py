"""collect-demos: roll an expert out in ManiSkill, keep successful trajectories until N, write BC shards.

Attempt k starts from seed `episode_seed(seed, k)`; attempts run in worker processes (one env set each) and
the kept trajectories are the first N successful attempts by index, so the output does not depend on the
number of workers or on timing. Each finished attempt is staged (tar + npz + json) in OUT/<task>/.staging;
a killed collection reruns only the attempts not yet staged.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..engines import UnitLost, engine_session, run_units, task_pool
from ..engines.local import SIMULATOR, startup_errors
from ..errors import ConfigError, DprDataError, OutputError
from ..shards.manifest import Manifest, write_json_atomic, write_manifest
from ..shards.output_dir import begin_output, commit_output
from ..storage import as_path
from .config import CollectDemosConfig
from .output import KIND, STAGING, StagedTrajectory, clear_task_output, stage_trajectory, write_task_output

log = logging.getLogger(__name__)


def episode_seed(seed: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, attempt]).generate_state(1)[0])


# --- worker side ---------------------------------------------------------------------------------------

_ENVS = None


def _init_worker(cfg: CollectDemosConfig, lavapipe_threads: int | None) -> None:
    """Build the worker's envs. An error is one line (ours as it is, any other a ConfigError naming the task),
    which both engines raise from each attempt the worker takes, for the main process to report."""
    global _ENVS
    _ENVS = None  # a reused worker (a Ray session's) starts from nothing of an earlier run
    with startup_errors(cfg.task, ConfigError):  # a bad control mode, shader or policy
        _build_worker(cfg, lavapipe_threads)


def _build_worker(cfg: CollectDemosConfig, lavapipe_threads: int | None) -> None:
    global _ENVS
    if lavapipe_threads:
        os.environ["LP_NUM_THREADS"] = str(lavapipe_threads)  # one process per core: no oversubscription
    if cfg.policy_path is not None:
        import torch

        torch.set_num_threads(1)  # one env process per core: the policy must not take the others
        from .experts.policy import load_expert
        from .rollout import GOALS, ROBOT, ActionNoise, StepRecorder, recording_obs
        from .runtime import check_action_size, make_env

        env = make_env(cfg.task, robot_uids=ROBOT, max_episode_steps=cfg.max_episode_steps, control_mode=cfg.control_mode,
                       **recording_obs(cfg.image_size, cfg.depth, cfg.shader, cfg.cameras))
        expert = load_expert(cfg.policy_path, cfg.expert_name)
        if getattr(expert, "action_dim", None) is not None:
            check_action_size(env, expert.action_dim, f"--expert {cfg.expert}")
        _ENVS = (expert, StepRecorder(env, GOALS.get(cfg.task), ActionNoise(cfg.action_noise, cfg.action_noise_rho)))
        return
    from .experts.motion_planning import ActionRecorder
    from .rollout import ActionNoise, RenderEnvs

    _ENVS = RenderEnvs.create(cfg.task, cfg.control_mode, cfg.image_size, cfg.depth, cfg.max_episode_steps,
                              wrap_joint=ActionRecorder, shader=cfg.shader, cameras=cfg.cameras,
                              noise=ActionNoise(cfg.action_noise, cfg.action_noise_rho))


def _attempt(cfg: CollectDemosConfig, staging: Path, k: int) -> dict:
    """Plan from the attempt's seed; if the planner succeeds, render the converted rollout and stage it.
    (A policy expert acts in the recording env directly: its rollout is the trajectory.)"""
    seed = episode_seed(cfg.seed, k)
    record = {"attempt": k, "seed": seed, "planner_success": False, "success": False, "staged": None}
    if cfg.policy_path is not None:
        from .experts.policy import rollout

        expert, rec = _ENVS
        traj = rollout(expert, rec, cfg.task, seed, cfg.max_episode_steps, cfg.depth, source=f"{cfg.expert}:{cfg.task}")
        record["planner_success"] = record["success"] = traj.succeeded
        if traj.succeeded:
            record["staged"] = stage_trajectory(traj, k, staging, f"traj-{k:06d}", rec.action_space,
                                                 cfg.depth_codec).to_json()
        staging.mkdir(parents=True, exist_ok=True)
        write_json_atomic(staging / f"attempt-{k:06d}.json", record)
        return record
    from .experts.motion_planning import plan

    actions, ok = plan(_ENVS.joint, cfg.task, seed)
    if ok:
        record["planner_success"] = True
        traj = _ENVS.render_joint_actions(actions, seed, source=f"{cfg.expert}:{cfg.task}")
        record["success"] = traj.succeeded
        if traj.succeeded:
            record["staged"] = stage_trajectory(traj, k, staging, f"traj-{k:06d}", _ENVS.record.action_space,
                                                 cfg.depth_codec).to_json()
    staging.mkdir(parents=True, exist_ok=True)
    write_json_atomic(staging / f"attempt-{k:06d}.json", record)
    return record


# --- main side -----------------------------------------------------------------------------------------

def _staged_records(staging: Path) -> dict[int, dict]:
    done = {}
    for p in staging.glob("attempt-*.json"):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        st = r.get("staged")
        if st is not None and not (Path(st["tar"]).is_file() and Path(st["arrays"]).is_file()):
            continue
        done[int(r["attempt"])] = r
    return done


class CollectFailed(DprDataError):
    """The expert did not reach N successes within the attempt cap."""


def collect_demos(cfg: CollectDemosConfig) -> Manifest:
    cap = _preflight(cfg)
    with engine_session(cfg.engine, min(cfg.workers, cap), cfg.ray_address):  # before OUT is touched
        return _collect(cfg, cap)


def _preflight(cfg: CollectDemosConfig) -> int:
    """The task and the expert checked before anything starts or is written; returns the attempt cap (a saved
    expert's from its evaluated success rate)."""
    from .runtime import check_task

    check_task(cfg.task)
    if cfg.policy_path is None:
        from .experts.motion_planning import solutions

        if cfg.task not in solutions():
            raise ConfigError(f"--expert motion-planning has no solution for {cfg.task} (it has: {', '.join(solutions())})")
        return cfg.attempts_cap()
    from .experts.policy import check_compatible, load_expert

    expert = load_expert(cfg.policy_path, cfg.expert_name)  # in the workers only from here on
    check_compatible(expert, cfg.task, cfg.control_mode, cfg.image_size, cfg.depth, cfg.shader, cfg.expert, cfg.cameras)
    return cfg.attempts_cap(getattr(expert, "success_rate", None))


def _collect(cfg: CollectDemosConfig, cap: int) -> Manifest:
    final = as_path(cfg.out, OutputError) / cfg.task  # a folder, or a URL published to when complete
    old, out = begin_output(final, KIND, cfg.output_config(), cfg.overwrite, clear_task_output)  # out: final or staging
    if old is not None and old.complete:
        commit_output(out, final, clear_task_output)  # a URL's publish finished if it was cut short
        return old
    staging = out / STAGING
    write_manifest(out, Manifest(kind=KIND, config=cfg.output_config()))  # the options, so a rerun resumes
    done = _staged_records(staging)
    N = cfg.num_trajectories

    def selected() -> list[dict] | None:
        """The first N successes, once every attempt before the N-th success is done."""
        wins = []
        for k in range(cap):
            if k not in done:
                return None
            if done[k]["success"]:
                wins.append(done[k])
                if len(wins) == N:
                    return wins
        return wins  # all attempts done: fewer than N

    bar = tqdm(total=N, unit="traj", desc=f"collect {cfg.task}", disable=not cfg.progress, dynamic_ncols=True)
    bar.update(min(N, sum(r["success"] for r in done.values())))
    workers = min(cfg.workers, cap)
    with task_pool(cfg.engine, workers, initializer=_init_worker, initargs=(cfg, 1 if workers > 1 else None),
                   address=cfg.ray_address, preload=(SIMULATOR,)) as pool:
        todo = [k for k in range(cap) if k not in done] if selected() is None else []
        for k, f in run_units(pool, _attempt, todo, lambda k: (cfg, staging, k), workers):
            try:
                done[k] = f.result()
            except UnitLost as e:  # its worker died on every retry: what is staged stays, a rerun resumes
                raise CollectFailed(f"{cfg.task}: attempt {k} (seed {episode_seed(cfg.seed, k)}): {e}") from None
            if done[k]["success"]:
                bar.update()
            bar.set_postfix(success_rate=f"{sum(r['success'] for r in done.values()) / len(done):.0%}")
            if selected() is not None:  # the first N successes, every attempt before them done: the rest is moot
                break
    bar.close()
    wins = selected() or []
    attempts = max(done) + 1 if done else 0
    if len(wins) < N:
        raise CollectFailed(f"{cfg.task}: the expert succeeded {len(wins)} times in {attempts} attempts, "
                            f"{N} wanted (raise --max-attempts)")
    last = wins[-1]["attempt"]
    considered = [done[k] for k in range(last + 1)]
    staged = [StagedTrajectory(**r["staged"]).beside(staging) for r in wins]
    from .rollout import ROBOT

    manifest = Manifest(
        kind=KIND, config=cfg.output_config(), task=cfg.task, control_mode=cfg.control_mode, **staged[0].layout,
        image_size=cfg.image_size if cfg.cameras else None, depth=cfg.depth, shader=cfg.shader if cfg.cameras else None,
        robot=ROBOT, max_episode_steps=cfg.max_episode_steps,
        expert=cfg.expert, attempts=len(considered), trajectories=N, successes=N,
        success_rate=N / len(considered), planner_success_rate=sum(r["planner_success"] for r in considered) / len(considered),
        source=f"ManiSkill {_maniskill_version()} {cfg.expert}",
        **({"action_noise": {"std": cfg.action_noise, "rho": cfg.action_noise_rho}} if cfg.action_noise else {}),
    )
    manifest = write_task_output(out, cfg.task, staged, cfg.seed, cfg.shard_max_samples, cfg.shard_max_bytes, manifest)
    shutil.rmtree(staging, ignore_errors=True)
    commit_output(out, final, clear_task_output)  # an --overwrite replaces the previous build only now
    return manifest


def _maniskill_version() -> str:
    from importlib.metadata import version

    return version("mani-skill")
