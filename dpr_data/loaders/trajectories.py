"""Whole demo trajectories (seed and actions, in step order) of a demos split: what an RL expert's demo term and
its BC warm start replay in a state env, since the shards hold images and proprioception but not the
simulator's full state.

    demos = demo_trajectories(OUT / task, "train")
    demos.task, demos.control_mode, demos.robot, demos.max_episode_steps, demos.action_dim
    for t in demos.trajectories: t.trajectory, t.seed, t.actions (T, a) float32, t.success
"""

from __future__ import annotations

import os
import tarfile
from dataclasses import dataclass, field

import numpy as np

from ..errors import DprDataError
from ..shards.decode import DecodeError, decode_member
from .plan import ShardSpan
from .root import ShardRoot, check_complete, check_kind
from .stream import iter_span

KIND = "maniskill-demos"


@dataclass(frozen=True)
class DemoTrajectory:
    trajectory: int
    seed: int | None
    actions: np.ndarray  # (T, a) float32, in the demos' control mode
    success: bool
    executed: np.ndarray | None = None  # (T, a) what the env stepped, in a build with --action-noise (else: actions)

    @property
    def stepped(self) -> np.ndarray:
        """The actions to replay the trajectory with: those the recording env stepped."""
        return self.actions if self.executed is None else self.executed


@dataclass(frozen=True)
class DemoTrajectories:
    task: str
    control_mode: str
    robot: str | None
    max_episode_steps: int | None
    action_dim: int
    split: str
    trajectories: list[DemoTrajectory] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return sum(len(t.actions) for t in self.trajectories)


def _demos_manifest(root: ShardRoot, split: str):
    manifest = root.manifest()
    check_kind(manifest, KIND, root)
    check_complete(manifest, root)
    if split not in manifest.splits:
        raise DprDataError(f"{root}: no {split!r} split (has {', '.join(manifest.splits) or 'none'})")
    return manifest


def demo_info(path: str | os.PathLike, split: str = "train") -> DemoTrajectories:
    """What demo_trajectories says of a demos build without its trajectories (an empty list): task, control mode,
    robot, horizon, action width, from the manifest alone (no shard is read)."""
    extra = _demos_manifest(ShardRoot(path), split).model_extra
    return DemoTrajectories(task=extra["task"], control_mode=extra["control_mode"], robot=extra.get("robot"),
                            max_episode_steps=extra.get("max_episode_steps"), action_dim=int(extra["action_dim"]),
                            split=split)


def demo_trajectories(path: str | os.PathLike, split: str = "train") -> DemoTrajectories:
    """Every trajectory of `split` in OUT/<task> (a local folder or an fsspec URL), actions only (no images are
    decoded). A build of another kind, an unknown split or a damaged member is a DataError naming the file."""
    root = ShardRoot(path)
    manifest = _demos_manifest(root, split)
    steps: dict[int, dict[int, np.ndarray]] = {}
    executed: dict[int, dict[int, np.ndarray]] = {}
    meta: dict[int, tuple[int | None, bool]] = {}
    bad = root.damaged(manifest.splits[split].shards)
    if bad:
        raise DprDataError(bad[0][1])
    for shard in manifest.splits[split].shards:
        try:
            for key, members in iter_span(root, ShardSpan(shard.path, 0, shard.num_samples)):
                info = decode_member("json", members["json"])
                action = np.asarray(decode_member("npy", members["action.npy"]), np.float32).reshape(-1)
                t, s = int(info["trajectory"]), int(info["step"])
                steps.setdefault(t, {})[s] = action
                if "executed_action.npy" in members:
                    executed.setdefault(t, {})[s] = np.asarray(decode_member("npy", members["executed_action.npy"]),
                                                               np.float32).reshape(-1)
                seed = info.get("seed")
                meta[t] = (None if seed is None else int(seed), bool(meta.get(t, (None, False))[1] or info.get("success")))
        except (KeyError, DecodeError, ValueError, OSError, EOFError, tarfile.TarError) as e:
            raise DprDataError(f"{root / shard.path}: unreadable demo sample ({type(e).__name__}: {e})") from None
    trajs = []
    for t in sorted(steps):
        order = sorted(steps[t])
        if order != list(range(len(order))):
            raise DprDataError(f"{root}: trajectory {t} of split {split!r} has gaps in its steps")
        ran = None
        if t in executed:
            if sorted(executed[t]) != order:
                raise DprDataError(f"{root}: trajectory {t} of split {split!r} has executed actions for only some steps")
            ran = np.stack([executed[t][s] for s in order])
        trajs.append(DemoTrajectory(t, meta[t][0], np.stack([steps[t][s] for s in order]), meta[t][1], ran))
    return DemoTrajectories(**{**vars(demo_info(path, split)), "trajectories": trajs})
