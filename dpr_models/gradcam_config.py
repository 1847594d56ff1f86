"""The options of `dpr-train gradcam` (light: the CLI reads them without importing torch)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path


@dataclass(frozen=True)
class GradcamConfig:
    """Grad-CAM of a pretrained ResNet18 encoder on frames of a build-scannet output, as PNG grids."""

    encoder: Path
    """encoder.safetensors, a checkpoint folder holding it, or a run folder (uses checkpoints/last/encoder.safetensors)."""
    data: Path
    """A build-scannet output folder."""
    out: Path
    """Output folder: gradcam-NNN.png grids and gradcam.json."""
    split: str = "val"
    """Split whose frames are shown."""
    num_frames: int = 8
    """Frames to show (fewer if the split has fewer)."""
    frames_per_png: int = 4
    """Rows (frames) per PNG."""
    resolution: int = 224
    """Side of the square (centre-cropped) input, in pixels; also the size of every panel."""
    seed: int = 0
    """Seeds which frames are drawn (shard order and shuffle buffer): the same seed shows the same frames."""
    device: str = "auto"
    """cuda, cpu, or auto."""

    def __post_init__(self) -> None:
        for name in ("num_frames", "frames_per_png"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.resolution < 32:
            raise ValueError(f"--resolution must be >= 32 (the encoder's stride), got {self.resolution}")
        if not self.split:
            raise ValueError("--split must not be empty")
        if self.device != "auto":
            import torch  # here only: the CLI reads this class without torch

            try:
                torch.device(self.device)
            except (RuntimeError, ValueError):
                raise ValueError(f"--device must be cuda, cpu, cuda:N or auto, got {self.device!r}") from None

    def to_json(self) -> dict:
        return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}
