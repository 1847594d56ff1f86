"""The policy's options (a frozen dataclass: `dpr-train bc` exposes every field as a flag)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal


@dataclass(frozen=True)
class PolicyConfig:
    """The visual encoder, how proprioception enters, and the head's sizes."""

    encoder: str = "scratch"
    """scratch (random initialisation, trained with the policy), a weights file (our encoder.safetensors, or a
    torchvision resnet18 state dict), a pretraining checkpoint folder, or a pretraining run folder (its
    checkpoints/last); random: a random initialisation that may be frozen (a random-feature probe, on purpose)."""
    encoder_mode: Literal["finetune", "frozen"] = "finetune"
    """finetune: trained with the policy (at lr x --encoder-lr-mult); frozen: fixed weights, BN in eval mode."""
    encoder_lr_mult: float = 1.0
    """Learning-rate multiplier of the encoder when finetuned."""
    proprio: Literal["inject", "concat", "none"] = "inject"
    """inject: per-group MLP tokens + cross-attention (the paper); concat: flat state into the head (naive
    fusion); none: no state (Table III's ablation)."""
    groups: tuple[str, ...] = ()
    """Proprio groups used (empty: every group of the dataset but goal_pos, which the head gets as the goal)."""
    rgbd: bool = False
    """RGBD fusion: a 4-channel encoder on RGB + depth (needs demos recorded with --depth)."""
    token_dim: int = 8
    """Size of each proprio token (the paper: 8)."""
    group_hidden: int = 256
    """Hidden width of each group's MLP (the paper: 256)."""
    embed_dim: int = 64
    """d: the attention's query/key/value size."""
    head_hidden: tuple[int, ...] = (256, 128)
    """Hidden widths of the action head (the paper: 256, 128)."""

    def __post_init__(self) -> None:
        for name in ("token_dim", "group_hidden", "embed_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.encoder_lr_mult < 0:
            raise ValueError(f"--encoder-lr-mult must be >= 0, got {self.encoder_lr_mult}")
        if not self.head_hidden or min(self.head_hidden) < 1:
            raise ValueError(f"--head-hidden must be positive widths, got {self.head_hidden}")

    @property
    def frozen(self) -> bool:
        """The encoder's weights stay as loaded (a finetuned encoder at lr x 0 counts: its BN statistics would
        drift otherwise)."""
        return self.encoder_mode == "frozen" or self.encoder_lr_mult == 0

    def to_json(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_json(cls, d: dict) -> PolicyConfig:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
