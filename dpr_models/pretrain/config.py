"""The options of `dpr-train pretrain`, as a frozen dataclass (the CLI is generated from it)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal


@dataclass(frozen=True)
class PretrainConfig:
    """Pretrain a ResNet18 on build-scannet shards: dpr (DPR), pixcontrast, pixpro (PixPro), moco (MoCo v2) or instance."""

    data: Path
    """A build-scannet output folder."""
    out: Path
    """Run folder: config.json, metrics.csv, tb/, checkpoints/<step>/, checkpoints/last."""
    method: Literal["dpr", "pixcontrast", "pixpro", "moco", "pri3d", "instance"] = "dpr"
    """dpr: DPR's pixel contrast on A_image x A_depth + alpha * instance; pixcontrast: the same on A_image only
    (PixPro's PixContrast ablation); pixpro: PixPro (pixel propagation, consistency on A_image at
    --pixpro-threshold) + alpha * instance; moco: MoCo v2 (queue, InfoNCE at --moco-tau, constant
    --moco-momentum); pri3d: Pri3D's 2D-2D contrast between two frames of one scene (PointInfoNCE over cells
    matched through depth and poses; its 2D-3D branch is not built); instance: the BYOL-form instance loss alone."""
    epochs: int = 50
    """Passes over the train split."""
    batch_size: int = 1024
    """Global batch (split evenly over the ranks)."""
    lr: float = 3e-4
    """Peak learning rate (LARS with trust coefficient 1: see dpr_models/optim/lars.py)."""
    final_lr: float = 1e-5
    """Learning rate at the end of the cosine."""
    warmup_fraction: float = 0.05
    """Share of the steps with a linear warm-up."""
    weight_decay: float = 1e-5
    """LARS weight decay (not on biases and normalisation parameters)."""
    momentum_start: float = 0.99
    """EMA momentum at step 0; it follows a cosine to 1."""
    tau: float = 0.06
    """Temperature of the pixel loss."""
    alpha: float = 1.0
    """Weight of the instance loss: loss = L_pix + alpha * L_ins, with L_pix the sum of both directions (as in the
    paper), each averaged over the (T, T') settings."""
    thresholds: Literal["tied", "grid"] = "tied"
    """(T, T') settings averaged: tied = (0.3, 0.3), (0.5, 0.5), (0.7, 0.7); grid = all 9 pairs."""
    depth_norm: Literal["max", "minmax"] = "minmax"
    """How depth is normalised before T': per-frame min-max over the valid cells of both views (T' is then a
    share of the frame's depth range), or divided by --max-depth (T' = 0.3 is then 3 m at 10 m: it rarely bites
    indoors). metrics.csv's depth_pruned_fraction shows how many image positives the depth mask removes."""
    max_depth: float = 10.0
    """Metres that normalise to 1 with --depth-norm max."""
    min_depth_span: float = 1.0
    """With --depth-norm minmax, the depth range is taken as at least this many metres, so sensor noise on a flat
    wall or table top is not stretched to the whole range (and T' does not prune positives at random)."""
    pixpro_threshold: float = 0.7
    """pixpro: T of its positive pairs (PixPro's 0.7)."""
    pixpro_gamma: float = 2.0
    """pixpro: the exponent of the propagation's similarity (PixPro's 2)."""
    queue_size: int = 65536
    """moco: keys in the queue (MoCo's 65536; inside DDP every rank's keys are gathered before they are queued)."""
    moco_tau: float = 0.2
    """moco: InfoNCE temperature (MoCo v2's 0.2)."""
    moco_momentum: float = 0.999
    """moco: the key encoder's EMA momentum, constant (MoCo's 0.999); the other methods follow --momentum-start's cosine."""
    pri3d_tau: float = 0.4
    """pri3d: PointInfoNCE temperature (PointContrast's and Pri3D's 0.4)."""
    pri3d_matches: int = 4092
    """pri3d: matched cell pairs per step and rank (a random subset when the rank's batch has more; Pri3D's 4092)."""
    pri3d_overlap: tuple[float, float] = (0.3, 0.7)
    """pri3d: the frame pairs' estimated overlap range (Pri3D's 30%-70%)."""
    low_resolution: int = 112
    """Crop size for the first part of training."""
    high_resolution: int = 224
    """Crop size after the switch."""
    switch_fraction: float = 0.9
    """Share of the epochs at low resolution (1.0: always low, 0.0: always high)."""
    num_workers: int = 4
    """DataLoader workers per rank."""
    augment: Literal["loader", "device", "device-decode"] = "loader"
    """Where the views are made: loader (all augmentations in the DataLoader workers; uint8 views are normalised
    on the device), device (workers crop, the photometric half runs batched on the device) or device-decode
    (workers decode only depth; JPEG decode, crops, pooling and photometric on the device: nvjpeg on CUDA).
    The same seed draws the same boxes and parameters in every mode."""
    color: Literal["twist", "hsv"] = "twist"
    """The colour jitter: twist (brightness, contrast, saturation and hue as one colour matrix per view, as DALI's
    ColorTwist: one pass) or hsv (torchvision's clamped steps, hue through HSV: several passes). Runs from before
    this option resume with hsv, which they used."""
    seed: int = 0
    """Seeds the model initialisation and the data order."""
    bf16: bool = True
    """bf16 autocast (CUDA and CPU; on a CPU without bf16 arithmetic it is emulated and many times slower: a
    warning says so)."""
    max_steps: int = 0
    """Stop after this many steps (0: run all epochs); the schedules still span all epochs."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (one is always written at the end)."""
    keep_checkpoints: int = 3
    """Newest checkpoints kept (older ones are deleted once a new one is written); 0 keeps all."""
    resume: bool = False
    """Continue from OUT/checkpoints/last."""
    device: str = "auto"
    """cuda, cpu, or auto."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        def flag(name: str) -> str:
            return f"--{name.replace('_', '-')}"

        for name in ("epochs", "batch_size", "low_resolution", "high_resolution", "checkpoint_every", "queue_size",
                     "pri3d_matches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{flag(name)} must be >= 1, got {getattr(self, name)}")
        for name in ("max_steps", "num_workers", "keep_checkpoints", "weight_decay", "alpha", "final_lr",
                     "min_depth_span"):
            if getattr(self, name) < 0:
                raise ValueError(f"{flag(name)} must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "tau", "max_depth", "moco_tau", "pixpro_threshold", "pixpro_gamma", "pri3d_tau"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{flag(name)} must be > 0, got {getattr(self, name)}")
        for name in ("switch_fraction", "momentum_start", "moco_momentum"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{flag(name)} must be in [0, 1], got {getattr(self, name)}")
        lo, hi = self.pri3d_overlap
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"--pri3d-overlap must be a range within [0, 1], got {lo} {hi}")
        if self.method == "pri3d" and self.augment != "loader":
            raise ValueError("--method pri3d makes its views in the loader: --augment loader")
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ValueError(f"--warmup-fraction must be in [0, 1), got {self.warmup_fraction}")

    def resolution(self, epoch: int) -> int:
        return self.low_resolution if epoch < round(self.switch_fraction * self.epochs) else self.high_resolution

    # what a resume may change: how the run executes, not what it computes
    RESUMABLE = ("resume", "progress", "device", "num_workers", "max_steps", "checkpoint_every", "keep_checkpoints",
                 "augment")

    def resume_mismatch(self, saved: dict) -> list[str]:
        """The options that differ from a run's saved config.json (those outside RESUMABLE)."""
        from ..checkpoint import resume_mismatch

        return resume_mismatch(saved, self.to_json(), self.RESUMABLE, paths=("data",))

    def to_json(self) -> dict:
        from dpr_data.loaders import location

        d = asdict(self)
        return {k: location(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v  # as JSON reads back
                for k, v in d.items()}  # where the run really read
