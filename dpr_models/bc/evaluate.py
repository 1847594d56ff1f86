"""Online evaluation of a BC checkpoint in the ManiSkill env its demos were recorded in.

Every episode starts from a seed of `OnlineObservations.eval_seeds` (never a seed of the demos, the same
list for every method evaluated on a dataset; with seeds="train", from the train demos' own seeds) and runs the whole horizon, as ManiSkill's baselines evaluate
(terminations ignored), so both of ManiSkill's rates are measured:
  success_once     the task was solved at some step: the paper-comparable rate (ManiSkill 2, which the paper
                   used, ended an evaluation episode at the first success), reported as `success_rate`
  success_at_end   solved at the last step
With end_at_success (ManiSkill 2's protocol) an episode ends at its first success instead: success_once is the
same per seed (the steps before it are the same), success_at_end is not measured (None), and `episode_end` says
so. Also per episode: return (sum of the env's rewards over its steps), first_success_step (-1 if never), steps
and simulated_steps (what its env ran: more than steps in a GPU batch that steps on until all have ended).

CPU simulator: `workers` processes, one env each, seeds dealt round-robin (results are per seed, so they do
not depend on the number of workers; the policy runs on the CPU there, one thread, in every process).
GPU simulator (physx_cuda): all episodes as one batch of envs, the policy on the GPU. ManiSkill seeds a GPU
batch as a whole (from the first seed of the list), so its episodes are reproducible and the same for every
method evaluated with the same seeds and count, but not the CPU episodes of the same seeds.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm import tqdm

from dpr_data.loaders import (
    SIMULATOR,
    DataError,
    OnlineObservations,
    ShardRoot,
    check_action_size,
    startup_errors,
    worker_pool,
)

from ..checkpoint import resolve_run_checkpoint, run_folder, shown_checkpoint
from ..devices import resolve_device, to_device, torch_threads
from ..policy.config import PolicyConfig
from ..policy.policy import BCPolicy
from .config import EvalOptions

log = logging.getLogger(__name__)
PAPER_METRIC = "success_once"


def load_policy(checkpoint: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[BCPolicy, dict]:
    """A BC checkpoint folder (config.json + model.safetensors) -> (policy in eval mode, its config)."""
    ckpt = Path(checkpoint)
    try:
        cfg = json.loads((ckpt / "config.json").read_text())
        spec = cfg["spec"]
        pcfg = PolicyConfig.from_json({**cfg["policy"], "encoder": "random"})  # the weights are in the checkpoint
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{ckpt}: not a bc checkpoint ({e})") from None
    policy = BCPolicy(pcfg, spec)
    policy.load_state_dict(load_file(str(ckpt / "model.safetensors"), device="cpu"))
    return policy.to(device).eval(), cfg


def resolve_checkpoint(run: Path, which: str = "best") -> Path:
    """A checkpoint folder, or RUN/checkpoints/<which> (best falls back to last); one line unless it is a bc one
    (a pretraining run's checkpoints hold model.safetensors too)."""
    ckpt = resolve_run_checkpoint(run, which, "model.safetensors", "bc")
    try:
        cfg = json.loads((ckpt / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{ckpt}: not a bc checkpoint (config.json: {e})") from None
    if not isinstance(cfg, dict) or not {"spec", "policy", "demos"} <= set(cfg):
        what = "a dpr-train pretrain checkpoint" if isinstance(cfg, dict) and "method" in cfg else "not a bc checkpoint"
        raise ValueError(f"{ckpt}: {what}; dpr-train eval acts with a dpr-train bc (or dapg) run")
    return ckpt


def _video_frame(views: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(views, axis=1)  # the cameras side by side


def write_video(path: Path, frames: list[np.ndarray], fmt: str, fps: int = 20) -> Path:
    import imageio.v2 as imageio

    path = path.with_suffix(f".{fmt}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "gif":
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    return path


def run_episodes(policy: BCPolicy, obs: OnlineObservations, env, seeds: list[int], device: torch.device,
                 record: set[int] = frozenset(), bar: tqdm | None = None,
                 end_at_success: bool = False) -> tuple[list[dict], dict[int, list]]:
    """Roll the policy out from each seed (a batch of len(seeds) envs when the env is batched, else one by one);
    with end_at_success an episode ends at its first success (a batch steps on until all have succeeded, the
    steps after an episode's success counted for none of its results)."""
    check_action_size(env, policy.spec["action_dim"], str(obs.root))
    n_env = int(getattr(env.unwrapped, "num_envs", 1))
    horizon = obs.max_steps(env)
    results, videos = [], {}
    for start in range(0, len(seeds), n_env):
        batch_seeds = seeds[start:start + n_env]
        if len(batch_seeds) < n_env:
            raise ValueError(f"{len(seeds)} episodes do not fill batches of {n_env} envs")
        raw, _ = env.reset(seed=batch_seeds if n_env > 1 else batch_seeds[0], options={"reconfigure": True})
        once = np.zeros(n_env, bool)
        first = np.full(n_env, -1)
        ret = np.zeros(n_env)
        success = np.zeros(n_env, bool)
        frames = {s: [] for s in batch_seeds if s in record}
        simulated = 0  # env steps this batch ran (a batched env steps on past an episode's end)
        for t in range(horizon):
            b = obs.batch(raw, env)
            for i, s in enumerate(batch_seeds):
                if s in frames and not (end_at_success and once[i]):
                    frames[s].append(_video_frame(b["frames"][i]))
            with torch.no_grad():
                x = to_device(b, device)
                action = obs.action(policy(x["images"], x["proprio"], x["goal"]))
            raw, reward, _, _, info = env.step(torch.from_numpy(action) if n_env > 1 else action[0])
            simulated += 1
            running = ~once if end_at_success else np.ones(n_env, bool)  # episodes this step belongs to
            success = np.asarray(torch.as_tensor(info.get("success", False)).cpu()).reshape(-1).astype(bool)
            success = np.broadcast_to(success, (n_env,))
            first = np.where(success & ~once, t + 1, first)
            once |= success
            ret += np.where(running, np.asarray(torch.as_tensor(reward).cpu(), np.float64).reshape(-1), 0.0)
            if end_at_success and once.all():
                break
        for i, s in enumerate(batch_seeds):
            ended = end_at_success and once[i]
            results.append({"seed": int(s), "success_once": bool(once[i]),
                            "success_at_end": None if end_at_success else bool(success[i]),
                            "return": float(ret[i]), "first_success_step": int(first[i]),
                            "steps": int(first[i]) if ended else horizon, "simulated_steps": simulated})
        videos.update(frames)
        if bar is not None:
            bar.update(len(batch_seeds))
    return results, videos


_WORKER: dict = {}


def _init_worker(checkpoint: str, demos: str, depth: bool, max_steps: int) -> None:
    os.environ["LP_NUM_THREADS"] = "1"  # one process per core: lavapipe would oversubscribe
    torch.set_num_threads(1)
    with startup_errors(demos, DataError):  # the checkpoint loaded in the main process: the env or demos failed
        policy, _ = load_policy(checkpoint)
        obs = OnlineObservations(demos, depth=depth)
        _WORKER.update(policy=policy, obs=obs, env=obs.make_env(max_steps or None))


def _worker_run(seeds: list[int], record: list[int], end_at_success: bool) -> tuple[list[dict], dict[int, list]]:
    return run_episodes(_WORKER["policy"], _WORKER["obs"], _WORKER["env"], seeds, torch.device("cpu"), set(record),
                        end_at_success=end_at_success)


ACTS_ON = ("task", "control_mode", "robot", "proprio_groups", "cameras", "image_size")  # what a policy was built for


def dataset_of(checkpoint: Path, cfg: dict) -> Path:
    """The demos a checkpoint's observation pipeline comes from: the run's --demos, else the copy of their
    manifest, stats and index kept in RUN/dataset (a run stays usable when the shards move). A relative --demos
    (a shipped policy's `dataset`) is relative to the run folder."""
    run = run_folder(checkpoint)
    demos = Path(cfg["demos"])
    demos = demos if demos.is_absolute() else run / demos
    if (demos / "manifest.json").exists():
        return demos
    return run / "dataset"


def check_acts_on(checkpoint: Path, cfg: dict, demos: str | os.PathLike) -> None:
    """One line unless `demos` describe the env and observations the policy was trained on (its own demos' manifest,
    kept in the run): another task, control mode, robot, proprio groups, cameras or image size would run and score
    a meaningless 0%."""
    kept = run_folder(Path(checkpoint)) / "dataset"  # the manifest as trained on: a --demos rebuilt since differs
    own = kept if (kept / "manifest.json").exists() else dataset_of(Path(checkpoint), cfg)
    a, b = (ShardRoot(p).manifest().model_extra or {} for p in (own, demos))
    diffs = [f"{k} {b.get(k)!r}, the policy's {a.get(k)!r}" for k in ACTS_ON if a.get(k) != b.get(k)]
    if diffs:
        raise DataError(f"{demos}: not demos this policy can act on ({'; '.join(diffs)}; its own: {own})")


def evaluate_checkpoint(checkpoint: str | os.PathLike, demos: str | os.PathLike, opts: EvalOptions,
                        device: str = "auto", video_dir: Path | None = None, progress: bool = True) -> dict:
    """Evaluate one checkpoint; returns the results (see the module doc), videos written to video_dir."""
    policy, cfg = load_policy(checkpoint, "cpu")
    check_acts_on(Path(checkpoint), cfg, demos)
    depth = cfg["spec"]["in_channels"] == 4
    obs = OnlineObservations(demos, depth=depth)
    if opts.seeds == "train":
        seeds = obs.split_seeds("train")[:opts.episodes]
        if len(seeds) < opts.episodes:
            raise DataError(f"{demos}: --seeds train: the train split has {len(seeds)} demos with a seed, "
                            f"--episodes asks for {opts.episodes}")
    else:
        seeds = obs.eval_seeds(opts.episodes, opts.eval_seed)
    record = set(seeds[:opts.save_videos])
    t0 = time.perf_counter()
    bar = tqdm(total=len(seeds), unit="episode", desc=f"eval {obs.task}", disable=not progress, dynamic_ncols=True)
    if opts.sim_backend == "physx_cuda" or opts.workers == 1:
        dev = resolve_device(device) if opts.sim_backend == "physx_cuda" else torch.device("cpu")  # as the workers do
        with startup_errors(str(demos), DataError):  # as a worker's: one line
            env = obs.make_env(opts.max_episode_steps or None,
                               num_envs=len(seeds) if opts.sim_backend == "physx_cuda" else 1, sim_backend=opts.sim_backend)
        try:  # on the CPU one thread, as in the worker processes: the same floats, so the same episodes
            with torch_threads(1 if dev.type == "cpu" else None):
                episodes, videos = run_episodes(policy.to(dev), obs, env, seeds, dev, record, bar, opts.end_at_success)
        finally:
            env.close()
    else:
        chunks = [seeds[i::opts.workers] for i in range(opts.workers)]
        episodes, videos = [], {}
        # forked by a clean forkserver (ManiSkill/SAPIEN and torch threads do not survive a fork of this
        # process), the simulator and this module imported there once; a Ctrl-C ends the workers quietly
        with worker_pool(opts.workers, initializer=_init_worker,
                         initargs=(str(checkpoint), str(demos), depth, opts.max_episode_steps),
                         preload=(SIMULATOR, __name__)) as pool:
            futures = [pool.submit(_worker_run, c, [s for s in c if s in record], opts.end_at_success)
                       for c in chunks if c]
            for f in futures:
                eps, vids = f.result()
                episodes += eps
                videos.update(vids)
                bar.update(len(eps))
        order = {s: i for i, s in enumerate(seeds)}
        episodes.sort(key=lambda e: order[e["seed"]])
    bar.close()
    seconds = time.perf_counter() - t0
    video_files = []
    if video_dir is not None:
        for i, s in enumerate(seeds[:opts.save_videos]):
            if videos.get(s):
                video_files.append(str(write_video(video_dir / f"episode-{i:03d}-seed-{s}", videos[s], opts.video_format)))
    rate = lambda k: float(np.mean([e[k] for e in episodes]))  # noqa: E731
    return {
        "task": obs.task, "checkpoint": shown_checkpoint(checkpoint), "epoch": cfg.get("epoch"),
        "success_rate": rate(PAPER_METRIC), "success_rate_metric": PAPER_METRIC,
        "success_once": rate("success_once"),
        "success_at_end": None if opts.end_at_success else rate("success_at_end"),
        "episode_end": "first success (success_once is all there is)" if opts.end_at_success else "horizon",
        "mean_return": rate("return"), "mean_first_success_step": float(np.mean(
            [e["first_success_step"] for e in episodes if e["first_success_step"] >= 0] or [-1])),
        "episodes": len(episodes), "max_episode_steps": obs.horizon(opts.max_episode_steps or None),
        "seeds": seeds, "seed_set": opts.seeds, "eval_seed": opts.eval_seed, "sim_backend": opts.sim_backend, "workers": opts.workers,
        "seeding": "per episode" if opts.sim_backend == "physx_cpu" else "per batch (ManiSkill GPU envs)",
        "seconds": seconds, "env_steps_per_s": sum(e["simulated_steps"] for e in episodes) / seconds,
        "per_episode": episodes, "videos": video_files,
    }
