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
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from ..errors import ConfigError, DprDataError
from ..shards.manifest import Manifest, write_json_atomic, write_manifest
from ..shards.output_dir import begin_output, commit_output
from ..workers import worker_pool
from .output import KIND, STAGING, StagedTrajectory, clear_task_output, stage_trajectory, write_task_output

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CollectDemosConfig:
    """Collect expert demonstrations of a ManiSkill 3 task into BC shards (two RGB views, named proprio groups)."""

    task: str
    """ManiSkill 3 task id, e.g. PickCube-v1, StackCube-v1."""
    out: Path
    """Output folder; the task's shards go to OUT/<task>/."""
    expert: str = "motion-planning"
    """motion-planning (ManiSkill's own Panda solutions), policy:PATH (a dpr-train bc run or checkpoint), dapg:RUN or
    rlpd:RUN (a dpr-train dapg state expert), or any NAME:PATH registered under the dpr.experts entry points; a
    saved policy is rolled out in the recording env (see experts/policy.py)."""
    num_trajectories: int = 10
    """Successful trajectories to keep."""
    control_mode: str = "pd_ee_delta_pose"
    """Control mode of the recorded actions (the planner acts in pd_joint_pos; converted as ManiSkill's replay tool does)."""
    image_size: int = 128
    """Side of the square camera images."""
    depth: bool = False
    """Also record each camera's depth (uint16 mm)."""
    shader: Literal["minimal", "default", "rt", "rt-med", "rt-fast"] = "minimal"
    """SAPIEN shader pack of the cameras: minimal (ManiSkill's default for sensors, fastest), default, or the ray
    tracers (rt*: a GPU renderer's job)."""
    max_episode_steps: int = 300
    """Episode limit for the rollouts (motion-planned demos run past the tasks' 50-step default)."""
    seed: int = 0
    """Seeds the attempts' episode seeds and the 8/1/1 split."""
    max_attempts: int = 0
    """Give up after this many attempts (0: 2 * N + 10 for the planner, 3 * N for a saved policy)."""
    workers: int = 1
    """Env processes (ManiSkill on CPU runs one env per process)."""
    shard_max_samples: int = 2000
    """At most this many steps per shard."""
    shard_max_bytes: int = 256 * 2**20
    """At most this many bytes per shard."""
    overwrite: bool = False
    """Replace an output built with other options."""
    progress: bool = True
    """Show a progress bar (trajectories/s, success rate)."""

    def __post_init__(self) -> None:
        if self.expert != "motion-planning":
            from .experts.policy import expert_names

            name, sep, path = self.expert.partition(":")
            if not sep or not path or name not in expert_names():
                raise ConfigError(f"--expert {self.expert!r}: choose motion-planning or NAME:PATH with NAME one of "
                                  f"{', '.join(expert_names()) or '(none registered: reinstall dpr)'}")
        for name in ("num_trajectories", "image_size", "max_episode_steps", "workers", "shard_max_samples",
                     "shard_max_bytes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")

    @property
    def policy_path(self) -> str | None:
        """PATH of a saved-policy expert NAME:PATH (None for the planner)."""
        return None if self.expert == "motion-planning" else self.expert.partition(":")[2]

    @property
    def expert_name(self) -> str:
        return self.expert.partition(":")[0]

    @property
    def attempts_cap(self) -> int:
        if self.max_attempts:
            return self.max_attempts
        return 3 * self.num_trajectories if self.policy_path is not None else 2 * self.num_trajectories + 10

    def output_config(self) -> dict:
        d = asdict(self)
        for k in ("out", "workers", "overwrite", "progress", "max_attempts"):
            d.pop(k)
        return d


def episode_seed(seed: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, attempt]).generate_state(1)[0])


# --- worker side ---------------------------------------------------------------------------------------

_ENVS = None
_INIT_ERROR: str | None = None


def _init_worker(cfg: CollectDemosConfig, lavapipe_threads: int | None) -> None:
    """Build the worker's envs; an error is kept and raised by its first attempt, so the main process reports
    it in one line (an initializer that raises only breaks the pool, and its message is lost)."""
    global _INIT_ERROR
    try:
        _build_worker(cfg, lavapipe_threads)
    except Exception as e:  # noqa: BLE001 - any start-up failure (bad control mode, shader, policy) is reported
        _INIT_ERROR = str(e) if isinstance(e, DprDataError) else f"{cfg.task}: {type(e).__name__}: {e}"


def _build_worker(cfg: CollectDemosConfig, lavapipe_threads: int | None) -> None:
    global _ENVS
    if lavapipe_threads:
        os.environ["LP_NUM_THREADS"] = str(lavapipe_threads)  # one process per core: no oversubscription
    if cfg.policy_path is not None:
        import torch

        torch.set_num_threads(1)  # one env process per core: the policy must not take the others
        from .experts.policy import load_expert
        from .rollout import GOALS, ROBOT, StepRecorder
        from .runtime import check_action_size, make_env

        env = make_env(cfg.task, robot_uids=ROBOT, max_episode_steps=cfg.max_episode_steps,
                       obs_mode="rgbd" if cfg.depth else "rgb", control_mode=cfg.control_mode,
                       sensor_configs=dict(width=cfg.image_size, height=cfg.image_size, shader_pack=cfg.shader))
        expert = load_expert(cfg.policy_path, cfg.expert_name)
        if getattr(expert, "action_dim", None) is not None:
            check_action_size(env, expert.action_dim, f"--expert {cfg.expert}")
        _ENVS = (expert, StepRecorder(env, GOALS.get(cfg.task)))
        return
    from .experts.motion_planning import ActionRecorder
    from .rollout import RenderEnvs

    _ENVS = RenderEnvs.create(cfg.task, cfg.control_mode, cfg.image_size, cfg.depth, cfg.max_episode_steps,
                              wrap_joint=ActionRecorder, shader=cfg.shader)


def _attempt(cfg: CollectDemosConfig, staging: Path, k: int) -> dict:
    """Plan from the attempt's seed; if the planner succeeds, render the converted rollout and stage it.
    (A policy expert acts in the recording env directly: its rollout is the trajectory.)"""
    if _INIT_ERROR is not None:
        raise ConfigError(_INIT_ERROR)
    seed = episode_seed(cfg.seed, k)
    record = {"attempt": k, "seed": seed, "planner_success": False, "success": False, "staged": None}
    if cfg.policy_path is not None:
        from .experts.policy import rollout

        expert, rec = _ENVS
        traj = rollout(expert, rec, cfg.task, seed, cfg.max_episode_steps, cfg.depth, source=f"{cfg.expert}:{cfg.task}")
        record["planner_success"] = record["success"] = traj.succeeded
        if traj.succeeded:
            record["staged"] = stage_trajectory(traj, k, staging, f"traj-{k:06d}", rec.action_space).to_json()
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
            record["staged"] = stage_trajectory(traj, k, staging, f"traj-{k:06d}", _ENVS.record.action_space).to_json()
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
    from .runtime import check_task

    check_task(cfg.task)
    if cfg.policy_path is not None:
        from .experts.policy import check_compatible, load_expert

        check_compatible(load_expert(cfg.policy_path, cfg.expert_name), cfg.task, cfg.control_mode, cfg.image_size, cfg.depth,
                         cfg.shader, cfg.expert)
    else:
        from .experts.motion_planning import solutions

        if cfg.task not in solutions():
            raise ConfigError(f"--expert motion-planning has no solution for {cfg.task} (it has: {', '.join(solutions())})")
    final = Path(cfg.out) / cfg.task
    old, out = begin_output(final, KIND, cfg.output_config(), cfg.overwrite, clear_task_output)  # out: final or staging
    if old is not None and old.complete:
        return old
    staging = out / STAGING
    write_manifest(out, Manifest(kind=KIND, config=cfg.output_config()))  # the options, so a rerun resumes
    done = _staged_records(staging)
    N, cap = cfg.num_trajectories, cfg.attempts_cap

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
    with worker_pool(workers, initializer=_init_worker, initargs=(cfg, 1 if workers > 1 else None)) as pool:
        todo = iter(k for k in range(cap) if k not in done)
        running = {}
        while (wins := selected()) is None:
            while len(running) < workers and (k := next(todo, None)) is not None:
                running[pool.submit(_attempt, cfg, staging, k)] = k
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                k = running.pop(f)
                done[k] = f.result()
                if done[k]["success"]:
                    bar.update()
                tried = len(done)
                bar.set_postfix(success_rate=f"{sum(r['success'] for r in done.values()) / tried:.0%}")
        for f in running:
            f.cancel()
    bar.close()
    wins = selected() or []
    attempts = max(done) + 1 if done else 0
    if len(wins) < N:
        raise CollectFailed(f"{cfg.task}: the expert succeeded {len(wins)} times in {attempts} attempts, "
                            f"{N} wanted (raise --max-attempts)")
    last = wins[-1]["attempt"]
    considered = [done[k] for k in range(last + 1)]
    staged = [StagedTrajectory(**r["staged"]) for r in wins]
    from .rollout import ROBOT

    manifest = Manifest(
        kind=KIND, config=cfg.output_config(), task=cfg.task, control_mode=cfg.control_mode, **staged[0].layout,
        image_size=cfg.image_size, depth=cfg.depth, shader=cfg.shader, robot=ROBOT, max_episode_steps=cfg.max_episode_steps,
        expert=cfg.expert, attempts=len(considered), trajectories=N, successes=N,
        success_rate=N / len(considered), planner_success_rate=sum(r["planner_success"] for r in considered) / len(considered),
        source=f"ManiSkill {_maniskill_version()} {cfg.expert}",
    )
    manifest = write_task_output(out, cfg.task, staged, cfg.seed, cfg.shard_max_samples, cfg.shard_max_bytes, manifest)
    shutil.rmtree(staging, ignore_errors=True)
    commit_output(out, final, clear_task_output)  # an --overwrite replaces the previous build only now
    return manifest


def _maniskill_version() -> str:
    from importlib.metadata import version

    return version("mani-skill")
