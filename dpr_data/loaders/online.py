"""Live observations for evaluation: the simulator a demos dataset was recorded in, seen through the same
transform as its shards, so a policy is evaluated on exactly the inputs it was trained on.

    obs = OnlineObservations(OUT / task)              # reads manifest.json, stats.json, index.parquet
    env = obs.make_env(max_episode_steps=200)         # same task, robot, control mode, cameras, image size, shader
    raw, _ = env.reset(seed=obs.eval_seeds(1)[0])
    batch = obs.batch(raw, env)                       # {images (N,C,2H,W), proprio {group: (N,d)}, goal (N,g)}
    action = obs.action(policy_output)                # unnormalised with stats.json, clipped to the action space

`eval_seeds(n)` are episode seeds disjoint from every trajectory seed in the dataset (all splits), the same
for every method evaluated on it. `make_state_env(task, ...)` is the same simulator seen as ManiSkill's flat
state vector (the RL experts' observation), `check_task(task)` its one-line check of task and assets.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from ..errors import DprDataError
from ..maniskill.observations import camera_images, flatten, proprio_groups
from ..maniskill.runtime import check_action_size  # noqa: F401  (re-exported for the trainers)
from ..shards.manifest import INDEX_NAME, read_manifest
from .bc import BCTransform, check_has_images, read_stats
from .root import check_kind

KIND = "maniskill-demos"
EVAL_TAG = 0x6576616C  # "eval": keeps evaluation seeds apart from collect-demos' SeedSequence([seed, attempt])


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _tree(d):
    return {k: _tree(v) for k, v in d.items()} if isinstance(d, dict) else _numpy(d)


class OnlineObservations:
    """The environment and observation pipeline of one demos dataset (OUT/<task>)."""

    def __init__(self, path: str | os.PathLike, normalize: bool = True, depth: bool = False):
        self.root = Path(path)
        manifest = read_manifest(self.root)
        check_kind(manifest, KIND, self.root)
        self.extra = manifest.model_extra
        if depth and not self.extra.get("depth"):
            raise DprDataError(f"{self.root}: demos recorded without depth (collect them with --depth)")
        self.task = self.extra["task"]
        self.transform = BCTransform(self.extra, read_stats(self.root) if normalize else None, depth)
        self.layout = [(g["name"], g["stop"] - g["start"]) for g in self.extra["proprio_groups"]]
        space = self.extra.get("action_space") or {}
        self.low = None if space.get("low") is None else np.asarray(space["low"], np.float32)
        self.high = None if space.get("high") is None else np.asarray(space["high"], np.float32)

    @property
    def shader(self) -> str:
        """The camera shader pack the demos were rendered with (ManiSkill's sensor default when unrecorded)."""
        return self.extra.get("shader") or self.extra.get("config", {}).get("shader") or "minimal"

    @property
    def dataset_seeds(self) -> set[int]:
        """Episode seeds of every trajectory in the dataset (train, val and test)."""
        table = pq.read_table(self.root / INDEX_NAME, columns=["seed"])
        return {int(s) for s in table.column("seed").to_pylist() if s is not None}

    def split_seeds(self, split: str) -> list[int]:
        """Episode seeds of a split's trajectories, in trajectory order (a demo's own start, to play a policy from)."""
        rows = pq.read_table(self.root / INDEX_NAME, columns=["trajectory", "split", "seed"]).to_pylist()
        return [int(r["seed"]) for r in sorted(rows, key=lambda r: r["trajectory"])
                if r["split"] == split and r["seed"] is not None]

    def eval_seeds(self, n: int, base: int = 0) -> list[int]:
        """n episode seeds from `base`, skipping any seed a dataset trajectory started from."""
        taken, out, i = self.dataset_seeds, [], 0
        while len(out) < n:
            s = int(np.random.SeedSequence([EVAL_TAG, base, i]).generate_state(1)[0])
            if s not in taken and s not in out:
                out.append(s)
            i += 1
        return out

    def make_env(self, max_episode_steps: int | None = None, num_envs: int = 1, sim_backend: str = "physx_cpu",
                 render_videos: bool = False):
        """The recording env of collect-demos, rebuilt from the manifest (CPU: one env; GPU: num_envs)."""
        from ..maniskill.rollout import ROBOT
        from ..maniskill.runtime import make_env

        check_has_images(self.extra, self.root)  # the BC policies' env renders the dataset's cameras
        steps = self.horizon(max_episode_steps)
        size = int(self.extra["image_size"])
        shader = self.shader
        kwargs = dict(num_envs=num_envs, sim_backend=sim_backend, max_episode_steps=steps,
                      obs_mode="rgbd" if self.transform.depth else "rgb", control_mode=self.extra["control_mode"],
                      sensor_configs=dict(width=size, height=size, shader_pack=shader))
        robot = self.extra.get("robot", ROBOT)  # older builds without the field were all recorded with ROBOT
        if robot is not None:
            kwargs["robot_uids"] = robot
        env = make_env(self.task, **kwargs)
        env.unwrapped.dpr_max_steps = steps
        return env

    def horizon(self, max_episode_steps: int | None = None) -> int:
        """An episode's step limit: max_episode_steps, else the demos' recording limit."""
        cfg = self.extra.get("config", {})
        return max_episode_steps or int(self.extra.get("max_episode_steps") or cfg.get("max_episode_steps") or 300)

    def max_steps(self, env) -> int:
        return int(env.unwrapped.dpr_max_steps)

    def arrays(self, raw: dict, env) -> tuple[list[list[np.ndarray]], np.ndarray, np.ndarray, list | None]:
        """Per env: camera views (H, W, 3) uint8, flat proprio (N, D), goal (N, g), depth views or None."""
        from ..maniskill.rollout import GOALS

        obs = _tree(raw)
        agent, extra = obs["agent"], obs["extra"]
        n = len(agent["qpos"])
        goal_fn = GOALS.get(self.task)
        goal = None if goal_fn is None else _numpy(goal_fn(env.unwrapped)).reshape(n, -1)
        groups = proprio_groups(agent, extra, goal, where=self.task)
        got = [(k, v.shape[1]) for k, v in groups.items()]
        if got != self.layout:
            raise DprDataError(f"{self.root}: the env's proprio groups {got} differ from the dataset's {self.layout}")
        cams = obs["sensor_data"]
        missing = [c for c in self.transform.cameras if c not in cams]
        if missing:
            raise DprDataError(f"{self.root}: the env has no camera {missing[0]!r} (has {sorted(cams)})")
        rgb, dep = camera_images({c: cams[c] for c in self.transform.cameras}, self.transform.depth, where=self.task)
        views = [[rgb[c][i] for c in self.transform.cameras] for i in range(n)]
        depths = [[dep[c][i] for c in self.transform.cameras] for i in range(n)] if self.transform.depth else None
        return views, flatten(groups), groups["goal_pos"], depths

    def batch(self, raw: dict, env) -> dict:
        """A raw batched env observation -> the BC loader's tensors (batch = number of envs)."""
        views, flat, goal, depths = self.arrays(raw, env)
        s = [self.transform.encode(v, f, g, None if depths is None else depths[i])
             for i, (v, f, g) in enumerate(zip(views, flat, goal))]
        return {"images": torch.from_numpy(np.stack([x["images"] for x in s])),
                "proprio": {k: torch.from_numpy(np.stack([x["proprio"][k] for x in s])) for k in s[0]["proprio"]},
                "goal": torch.from_numpy(np.stack([x["goal"] for x in s])), "frames": views}

    def action(self, normalized: torch.Tensor) -> np.ndarray:
        """Policy output (N, a), normalised as in training -> env action (N, a) float32, clipped to the space."""
        a = _numpy(self.transform.unnormalize_action(normalized.detach().float().cpu())).astype(np.float32)
        if self.low is not None:
            a = np.clip(a, self.low, self.high)
        return a


def make_state_env(task: str, control_mode: str, max_episode_steps: int, robot: str | None = None, **kwargs):
    """A ManiSkill env of `task` observed as the flat `state` vector with the normalized_dense reward (what the RL
    experts train on): CPU unless kwargs say otherwise; robot None is the task's default robot. Simulator
    failures are one line (DataError)."""
    from ..maniskill.runtime import make_env

    kw = dict(obs_mode="state", control_mode=control_mode, reward_mode="normalized_dense",
              max_episode_steps=max_episode_steps, **kwargs)
    if robot:
        kw["robot_uids"] = robot
    return make_env(task, **kw)


def check_task(task: str) -> None:
    """One line (DataError) if `task` is unknown or its assets are missing."""
    from ..maniskill.runtime import check_task as check

    check(task)
