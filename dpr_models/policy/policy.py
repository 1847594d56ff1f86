"""The BC policy of the paper.

    images (B, C, 2H, W)  --ResNet18-->  z (B, 512, h, w)  -> m = h*w visual tokens (8 x 4 = 32 for 128x128 views)
    proprio {group: (B, d_i)}  --GroupTokenizer-->  (B, n, 8)  --CrossAttention(queries: tokens of z)-->  (B, m, d)
    head MLP [512 + d + g, 256, 128, a] on [mean-pooled z, mean-pooled attention output, goal (B, g)]
Variants: proprio="concat" feeds the flat state to the head instead ([512 + sum d_i + g, ...]); "none" drops it.
"""

from __future__ import annotations

import torch
from torch import nn

from ..encoders import ResNet18Encoder, resnet18_encoder, resolve_encoder_weights
from .config import PolicyConfig
from .proprio import CrossAttention, GroupTokenizer


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def used_groups(cfg: PolicyConfig, dims: dict[str, int]) -> dict[str, int]:
    """The proprio groups the policy reads, in the dataset's order."""
    if cfg.groups:
        unknown = [g for g in cfg.groups if g not in dims]
        if unknown:
            raise ValueError(f"--groups: {unknown[0]!r} is not a proprio group of the dataset ({', '.join(dims)})")
        return {k: d for k, d in dims.items() if k in cfg.groups}
    return {k: d for k, d in dims.items() if k != "goal_pos"}


class BCPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, spec: dict, encoder: ResNet18Encoder | None = None):
        """spec: the BC loader's `transform.spec()` ({proprio: {group: dim}, goal_dim, action_dim, in_channels})."""
        super().__init__()
        self.cfg, self.spec = cfg, spec
        if cfg.rgbd and spec["in_channels"] != 4:
            raise ValueError("--rgbd needs the loader's depth channel (bc_loader(depth=True))")
        self.encoder = encoder if encoder is not None else resnet18_encoder(spec["in_channels"])
        self.groups = used_groups(cfg, spec["proprio"]) if cfg.proprio != "none" else {}
        c = ResNet18Encoder.out_channels
        if cfg.proprio == "inject":
            self.tokenizer = GroupTokenizer(self.groups, cfg.group_hidden, cfg.token_dim)
            self.attention = CrossAttention(c, cfg.token_dim, cfg.embed_dim)
            extra = cfg.embed_dim
        else:
            extra = sum(self.groups.values())
        self.head_in = c + extra + spec["goal_dim"]
        self.head = mlp([self.head_in, *cfg.head_hidden, spec["action_dim"]])
        self.frozen = cfg.frozen
        if self.frozen:
            self.encoder.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.encoder.eval()  # frozen: BN statistics stay those of the weights loaded
        return self

    def forward(self, images: torch.Tensor, proprio: dict[str, torch.Tensor], goal: torch.Tensor,
                return_attention: bool = False):
        """-> actions (B, a) (normalised as the loader's targets); with return_attention, also (B, m, n) or None."""
        return self.from_features(self.encoder(images), proprio, goal, return_attention)

    def from_features(self, z: torch.Tensor, proprio: dict[str, torch.Tensor], goal: torch.Tensor,
                      return_attention: bool = False):
        """The policy after its encoder: z (B, 512, h, w) the encoder's map (a frozen encoder's, cached)."""
        tokens = z.flatten(2).transpose(1, 2)  # (B, m, 512)
        parts = [tokens.mean(1)]
        weights = None
        if self.cfg.proprio == "inject":
            out, weights = self.attention(tokens, self.tokenizer(proprio))
            parts.append(out.mean(1))
        elif self.cfg.proprio == "concat":
            parts.extend(proprio[k] for k in self.groups)
        if self.spec["goal_dim"]:
            parts.append(goal)
        action = self.head(torch.cat([p.float() for p in parts], dim=1))
        return (action, weights) if return_attention else action

    def param_groups(self, lr: float, weight_decay: float) -> list[dict]:
        """Optimizer groups: the encoder at lr x encoder_lr_mult (absent when frozen), the rest at lr."""
        enc = [p for p in self.encoder.parameters() if p.requires_grad]
        ids = {id(p) for p in self.encoder.parameters()}
        rest = [p for p in self.parameters() if id(p) not in ids]
        groups = [{"params": rest, "lr": lr, "weight_decay": weight_decay, "name": "policy"}]
        if enc and self.cfg.encoder_lr_mult > 0:
            groups.append({"params": enc, "lr": lr * self.cfg.encoder_lr_mult, "weight_decay": weight_decay,
                           "name": "encoder", "lr_mult": self.cfg.encoder_lr_mult})
        return groups


def build_policy(cfg: PolicyConfig, spec: dict) -> BCPolicy:
    """A policy with the encoder named by cfg.encoder (weights read from local files only)."""
    if cfg.encoder == "scratch" and cfg.frozen:
        raise ValueError("--encoder scratch with a frozen encoder (--encoder-mode frozen or --encoder-lr-mult 0) "
                         "would train the head on the features of random weights: name pretrained weights with "
                         "--encoder, or pass --encoder random to probe random features on purpose")
    weights = None if cfg.encoder in ("scratch", "random") else resolve_encoder_weights(cfg.encoder)
    return BCPolicy(cfg, spec, resnet18_encoder(spec["in_channels"], weights))
