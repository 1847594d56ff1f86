"""The options of `dpr-train bc` and `dpr-train eval` (frozen dataclasses; the CLI is generated from them)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ..policy.config import PolicyConfig

Flat = tyro.conf.OmitArgPrefixes  # --encoder, not --policy.encoder


@dataclass(frozen=True)
class EvalOptions:
    """Online evaluation in the ManiSkill env of the demos."""

    episodes: int = 50
    """Episodes per evaluation (their reset seeds: OnlineObservations.eval_seeds, disjoint from the demos')."""
    workers: int = 1
    """Env processes on the CPU simulator (one env each)."""
    max_episode_steps: int = 0
    """Horizon of an episode (0: the demos' max_episode_steps). Episodes run the whole horizon, as ManiSkill's
    baselines evaluate (success_once and success_at_end are both reported), unless --end-at-success."""
    end_at_success: bool = False
    """End each episode at its first success (ManiSkill 2's protocol, the paper's): success_once is then all there
    is (success_at_end is not measured), and evaluation takes fewer env steps. The success rate is the same."""
    eval_seed: int = 0
    """Base of the evaluation seeds (the same base gives every method the same episodes)."""
    seeds: Literal["held-out", "train"] = "held-out"
    """held-out: seeds no demo started from (OnlineObservations.eval_seeds); train: the train demos' own start seeds
    (the first --episodes of them), to tell closed-loop drift from a broken pipeline: a policy that fails from the
    very scenes it was trained on has not learnt them, one that succeeds there but not on held-out seeds generalises
    poorly. CPU simulator only (a GPU batch is seeded as a whole)."""
    sim_backend: Literal["physx_cpu", "physx_cuda"] = "physx_cpu"
    """physx_cpu: `workers` processes of one env; physx_cuda: all episodes as one batch of GPU envs."""
    save_videos: int = 0
    """Write the first N episodes of each evaluation as videos."""
    video_format: Literal["mp4", "gif"] = "mp4"
    """Video container (mp4 through imageio-ffmpeg, gif through pillow)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.max_episode_steps < 0 or self.save_videos < 0:
            raise ValueError("--max-episode-steps and --save-videos must be >= 0")
        if self.seeds == "train" and self.sim_backend == "physx_cuda":
            raise ValueError("--seeds train replays the demos' own scenes, one seed per episode: ManiSkill seeds a "
                             "batch of GPU envs as a whole, so it needs --sim-backend physx_cpu")


# what a --resume may change: how the run executes, not what it computes
RESUMABLE = ("resume", "progress", "device", "num_workers", "evaluation", "eval_every", "cache_features",
             "feature_cache")
SHIFT = 4  # --random-shift's default with a trained encoder (pixels)
# where and how a run ran, not what it computes: left out of a shipped policy's config (pipelines/recipes/ship_expert.py)
MACHINE = ("out", "progress", "resume", "device", "feature_cache")


@dataclass(frozen=True)
class BCConfig:
    """Finetune a BC policy on collect-demos / convert-demos shards, evaluating it online in ManiSkill."""

    demos: Path
    """A demos task folder: OUT/<task> of collect-demos or convert-demos."""
    out: Path
    """Run folder: config.json, metrics.csv, tb/, evals/, eval.json (the best), checkpoints/{last,best}."""
    policy: Annotated[PolicyConfig, Flat] = field(default_factory=PolicyConfig)
    evaluation: Annotated[EvalOptions, Flat] = field(default_factory=EvalOptions)
    epochs: int = 400
    """Passes over the train split (the paper: 400)."""
    eval_every: int = 40
    """Epochs between online evaluations (the paper: 40); the last epoch is always evaluated. 0: never."""
    batch_size: int = 64
    """Steps per batch."""
    random_shift: int | None = None
    """Image augmentation of the train split: each camera view padded by this many pixels (edge repeated) and
    cropped back at a random offset, per view and sample (DrQ's random shift). 0: none. Default: 4 with a trained
    encoder, 0 with a frozen one (whose features are then cached)."""
    cache_features: bool = True
    """A frozen encoder without --random-shift: compute its features once per (demos, encoder, image transform)
    and train on them (the encoder then never runs in training). --no-cache-features runs it at every step."""
    feature_cache: Path | None = None
    """Folder of the feature caches (default: $DPR_FEATURE_CACHE, else ~/.cache/dpr/features)."""
    lr: float = 3e-4
    """Peak learning rate (AdamW), cosine to --final-lr over the run."""
    final_lr: float = 1e-5
    """Learning rate at the end."""
    weight_decay: float = 1e-6
    """AdamW weight decay."""
    num_workers: int = 2
    """DataLoader workers."""
    seed: int = 0
    """Seeds the initialisation and the data order."""
    bf16: bool = False
    """bf16 autocast (worth it on CUDA; a CPU without bf16 arithmetic emulates it, many times slower: a warning says so)."""
    device: str = "auto"
    """cuda, cpu, or auto."""
    resume: bool = False
    """Continue from OUT/checkpoints/last."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0:
            raise ValueError(f"--eval-every must be >= 0, got {self.eval_every}")
        if self.random_shift is not None and self.random_shift < 0:
            raise ValueError(f"--random-shift must be >= 0 pixels, got {self.random_shift}")

    @property
    def shift(self) -> int:
        """--random-shift as resolved (its default depends on whether the encoder trains)."""
        if self.random_shift is not None:
            return self.random_shift
        return 0 if self.policy.frozen else SHIFT

    @property
    def cached(self) -> bool:
        """Train on cached features of the frozen encoder (it then never runs in training)."""
        return self.policy.frozen and self.cache_features and self.shift == 0

    def evaluates(self, epoch: int) -> bool:
        """Is there an online evaluation after epoch `epoch` (0-based)?"""
        if self.eval_every == 0:
            return False
        return (epoch + 1) % self.eval_every == 0 or epoch + 1 == self.epochs

    def to_json(self) -> dict:
        d = asdict(self)
        from dpr_data.loaders import location

        d["policy"] = self.policy.to_json()
        d["random_shift"] = self.shift
        return {k: location(v) if isinstance(v, Path) else v for k, v in d.items()}


@dataclass(frozen=True)
class EvalConfig:
    """Evaluate a BC run (its best or last checkpoint) online in ManiSkill; writes RUN/eval-<checkpoint>.json."""

    policy: Path
    """A bc run folder, or one of its checkpoint folders."""
    evaluation: Annotated[EvalOptions, Flat] = field(default_factory=EvalOptions)
    demos: Path | None = None
    """The demos the policy's observation pipeline comes from (default: the run's --demos)."""
    checkpoint: Literal["best", "last"] = "best"
    """Which checkpoint of a run folder (best: highest success rate; falls back to last)."""
    out: Path | None = None
    """Where to write the results (default: RUN/eval-<checkpoint>.json, videos in RUN/videos)."""
    device: str = "auto"
    """cuda, cpu, or auto (the policy's device)."""
    progress: bool = True
    """Show a progress bar."""
