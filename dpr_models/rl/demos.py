"""Demo transitions for the expert: each train trajectory of a demos folder replayed from its seed in a state env
(the shards hold images and proprioception, not the simulator's state), in the demos' own control mode. A build
with --action-noise is replayed with the actions its env stepped; its transitions keep the expert's own actions.

A replay that does not succeed is left out (its states are not the demo's); the count is reported. Each
transition keeps the simulator's state before its action as well (where `--demo-resets` starts episodes). The result
is cached in RUN/demos.safetensors, so a resumed run never replays again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from dpr_data.loaders import DataError, demo_info, demo_trajectories, startup_errors

from .envs import make_state_env, state_obs

log = logging.getLogger(__name__)


@dataclass
class DemoTransitions:
    obs: torch.Tensor        # (M, D) float32
    actions: torch.Tensor    # (M, a) float32 in [-1, 1]
    rewards: torch.Tensor    # (M,) normalized_dense
    next_obs: torch.Tensor   # (M, D)
    terminated: torch.Tensor  # (M,) bool: the replay succeeded at that step
    trajectories: int        # replayed to success
    replayed: int            # replayed in all
    states: torch.Tensor | None = None  # (M, S) the simulator's state before each action (env.get_state(); None in
                                        # a cache replayed before demo resets existed)
    first: torch.Tensor | None = None   # (J,) int64: each demo's first transition (None in a cache replayed before
                                        # --demo-until existed: each demo then ends at its only success)
    until: str = "success"              # replayed to each demo's first success, or to its last (end)
    stepped: torch.Tensor | None = None  # (M, a) the actions the env stepped where they are not `actions` (a build
                                         # with --action-noise: `actions` are the expert's labels)

    def transitions(self, field: str) -> torch.Tensor:
        """A field of the (obs, action, reward, next_obs) transitions as they happened: the stepped actions."""
        if field == "actions" and self.stepped is not None:
            return self.stepped
        return getattr(self, field)

    def __len__(self) -> int:
        return len(self.actions)

    def first_steps(self) -> np.ndarray:
        """(J,) int64: index of each replayed demo's first transition (they are contiguous, in order)."""
        if self.first is not None:
            return self.first.numpy().astype(np.int64)
        ends = torch.nonzero(self.terminated).flatten().numpy()
        return np.concatenate([[0], ends[:-1] + 1]).astype(np.int64)

    def start_steps(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Where demo resets may start, from the first k demos: each demo's transitions up to the one whose step
        first succeeds (a demo kept to its end goes on from a success: no start there). (indices into the
        transitions, each demo's first position among them)."""
        first = self.first_steps()[:k]
        ends = np.append(self.first_steps()[1:], len(self))[:k]
        term = self.terminated.numpy()
        cut = [f + int(np.flatnonzero(term[f:e])[0]) + 1 for f, e in zip(first, ends)]
        idx = np.concatenate([np.arange(f, c) for f, c in zip(first, cut)]).astype(np.int64)
        return idx, np.concatenate([[0], np.cumsum(np.subtract(cut, first))[:-1]]).astype(np.int64)

    def save(self, path: Path) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        t = {k: getattr(self, k).contiguous() for k in ("obs", "actions", "rewards", "next_obs", "terminated", "states",
                                                        "first", "stepped") if getattr(self, k) is not None}
        meta = {"trajectories": str(self.trajectories), "replayed": str(self.replayed), "until": self.until}
        save_file(t, str(tmp), metadata=meta)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, until: str | None = None) -> DemoTransitions:
        """A cache as saved; `until`: the demo_until it must have been replayed with (a cache from before the
        option: success), else ValueError."""
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            meta = f.metadata()
        t = load_file(str(path))
        d = cls(**t, trajectories=int(meta["trajectories"]), replayed=int(meta["replayed"]),
                until=meta.get("until", "success"))
        if until is not None and d.until != until:
            raise ValueError(f"its demos were replayed with --demo-until {d.until}, the run has {until}")
        f = d.first_steps()
        ends = np.append(f[1:], len(d))
        if len(f) != d.trajectories or f[0] != 0 or (ends <= f).any() or not all(d.terminated[a:b].any() for a, b in zip(f, ends)):
            raise ValueError(f"its demo boundaries do not fit its {d.trajectories} demos of {len(d)} transitions")
        return d


def check_demos(demos: Path, task: str, control_mode: str) -> str:
    """The demos' control mode, after checking they are of `task` and (if given) `control_mode` (from the manifest
    alone: a run resumed from its cached demos.safetensors needs only the demos' manifest, stats and index)."""
    d = demo_info(demos, "train")
    if d.task != task:
        raise DataError(f"{demos}: demos of {d.task}, not --task {task}")
    if control_mode and d.control_mode != control_mode:
        raise DataError(f"{demos}: demos recorded in {d.control_mode}, not --control-mode {control_mode} (record them "
                        f"with collect-demos --control-mode {control_mode})")
    return d.control_mode


_REPLAY: dict = {}  # a replay worker's env (built once a process)


def _replay_one(env, t, until: str) -> dict | None:
    """One trajectory replayed from its seed: its rows up to its first (until "success") or last success, or None if
    it never succeeds."""
    env.reset(seed=t.seed, options={"reconfigure": True})  # as collect-demos rebuilt its scene
    obs = state_obs(env)[0]
    rows: dict[str, list] = {k: [] for k in REPLAY_FIELDS}
    succeeded = False
    for a, ran in zip(t.actions, t.stepped):  # a DART build: it stepped `ran`; `a` is the expert's label
        rows["states"].append(env.unwrapped.get_state()[0].cpu().numpy())
        nxt, r, term, _, info = env.step(torch.from_numpy(np.clip(ran, -1, 1))[None])
        nxt = nxt.cpu().numpy()[0]
        s = bool(np.asarray(info["success"].cpu()).reshape(-1)[0])
        for k, v in (("obs", obs), ("actions", np.clip(a, -1, 1)), ("rewards", float(r.cpu().reshape(-1)[0])),
                     ("next_obs", nxt), ("terminated", s), ("stepped", np.clip(ran, -1, 1))):
            rows[k].append(v)
        obs = nxt
        succeeded |= s
        if s and until == "success":
            break
    if not succeeded:
        return None
    last = len(rows["terminated"]) - rows["terminated"][::-1].index(True)  # to the last success
    return {k: v[:last] for k, v in rows.items()}


def _replay_worker_init(task: str, control_mode: str, horizon: int, robot: str | None) -> None:
    """Build the worker's env. An error is a DataError naming the task, which worker_pool raises from each of the
    worker's tasks, so the main process reports it in one line."""
    torch.set_num_threads(1)  # one process per core
    _REPLAY.clear()
    with startup_errors(task, DataError):  # a bad control mode, robot or renderer
        _REPLAY["env"] = make_state_env(task, control_mode, horizon, robot)


def _replay_worker(trajs: list, until: str) -> list[dict | None]:
    return [_replay_one(_REPLAY["env"], t, until) for t in trajs]


REPLAY_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated", "states", "stepped")
REPLAY_CHUNK = 8  # the most trajectories a worker replays per task (the progress bar's grain)


def replay_demos(demos: Path, task: str, control_mode: str, progress: bool = True,
                 until: str = "success", workers: int = 1) -> DemoTransitions:
    """Replay the train split's trajectories; every array in float32 and finite, or a DataError naming the step.
    Each is kept up to its first success (`until` "success") or to its last ("end": the expert's steps after
    the first too, such as the rest of ManiSkill's StackCube planner opening the gripper; `terminated` marks
    every step that ends in a success). A trajectory that never succeeds is left out. `workers` > 1 replays in
    that many env processes (each trajectory from its own seed in a rebuilt scene: the same transitions as one
    process, in the same order)."""
    if until not in ("success", "end"):
        raise ValueError(f"until: success or end, got {until!r}")
    d = demo_trajectories(demos, "train")
    trajs = [t for t in d.trajectories if t.seed is not None]
    if not trajs:
        raise DataError(f"{demos}: no train trajectory records its episode seed (nothing to replay)")
    for t in trajs:
        for a in (t.actions, t.stepped):
            if not np.isfinite(a).all():
                step = int(np.flatnonzero(~np.isfinite(a).all(1))[0])
                raise DataError(f"{demos}: trajectory {t.trajectory} has a non-finite action at step {step}")
    horizon = max(len(t.actions) for t in trajs) + 1
    bar = tqdm(total=len(trajs), desc=f"replay {task} demos", unit="traj", disable=not progress, dynamic_ncols=True)
    results: list[dict | None] = []
    try:
        if workers > 1 and len(trajs) > 1:
            from dpr_data.loaders import SIMULATOR, check_task, worker_pool

            check_task(task)  # one line for an unknown task or missing assets, before any process starts

            n = max(1, min(REPLAY_CHUNK, -(-len(trajs) // workers)))  # every worker busy, even on a few demos
            chunks = [trajs[i:i + n] for i in range(0, len(trajs), n)]
            with worker_pool(min(workers, len(chunks)), initializer=_replay_worker_init,
                             initargs=(task, control_mode, horizon, d.robot), preload=(SIMULATOR, __name__)) as pool:
                futures = [pool.submit(_replay_worker, c, until) for c in chunks]
                for f in futures:  # in the trajectories' order
                    results += f.result()
                    bar.update(len(results) - bar.n)
        else:
            env = make_state_env(task, control_mode, horizon, d.robot)
            try:
                for t in trajs:
                    results.append(_replay_one(env, t, until))
                    bar.update(1)
            finally:
                env.close()
    finally:
        bar.close()
    cols: dict[str, list] = {k: [] for k in REPLAY_FIELDS}
    ok, first = 0, []
    for rows in results:
        if rows is not None:
            ok += 1
            first.append(len(cols["obs"]))
            for k in cols:
                cols[k] += rows[k]
    if ok == 0:
        raise DataError(f"{demos}: none of the {len(trajs)} train trajectories succeeds when replayed from its seed in "
                        f"a state env ({control_mode}); were they recorded with another robot or control mode?")
    if ok < len(trajs):
        log.warning("%s: %d of %d demo replays did not succeed and are left out", demos, len(trajs) - ok, len(trajs))
    out = DemoTransitions(
        obs=torch.from_numpy(np.stack(cols["obs"]).astype(np.float32)),
        actions=torch.from_numpy(np.stack(cols["actions"]).astype(np.float32)),
        rewards=torch.tensor(cols["rewards"], dtype=torch.float32),
        next_obs=torch.from_numpy(np.stack(cols["next_obs"]).astype(np.float32)),
        terminated=torch.tensor(cols["terminated"], dtype=torch.bool), trajectories=ok, replayed=len(trajs),
        states=torch.from_numpy(np.stack(cols["states"]).astype(np.float32)), first=torch.tensor(first, dtype=torch.int64),
        until=until, stepped=(torch.from_numpy(np.stack(cols["stepped"]).astype(np.float32))
                              if any(t.executed is not None for t in trajs) else None))
    for k in ("obs", "next_obs", "states"):
        bad = ~torch.isfinite(getattr(out, k)).all(1)
        if bad.any():
            raise DataError(f"{demos}: a replayed demo state is not finite (transition {int(bad.nonzero()[0])})")
    return out
