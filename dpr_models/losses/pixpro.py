"""PixPro (Xie et al., CVPR 2021): the pixel-propagation module and the pixel-to-propagation consistency loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PixelPropagation(nn.Module):
    """y_i = sum_j s(x_i, x_j) g(x_j) over the cells j of the same view, s = max(cos(x_i, x_j), 0) ** gamma (PixPro:
    gamma = 2) and g a transform of `layers` 1x1 convolutions (PixPro's default: one, a linear layer)."""

    def __init__(self, dim: int, gamma: float = 2.0, layers: int = 1):
        super().__init__()
        self.gamma = gamma
        if layers == 1:
            self.transform = nn.Conv2d(dim, dim, 1)
        else:
            mods: list[nn.Module] = []
            for _ in range(layers - 1):
                mods += [nn.Conv2d(dim, dim, 1), nn.BatchNorm2d(dim), nn.ReLU(inplace=True)]
            self.transform = nn.Sequential(*mods, nn.Conv2d(dim, dim, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        value = F.normalize(self.transform(x), dim=1).flatten(2)  # (B, C, N)
        xn = F.normalize(x, dim=1).flatten(2)
        sim = torch.einsum("bci,bcj->bij", xn, xn).clamp_min(0) ** self.gamma  # (B, N, N)
        return torch.einsum("bcj,bij->bci", value, sim).reshape(b, c, h, w)


def consistency(y: torch.Tensor, x_key: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """One direction of the pixel-to-propagation consistency: y (B, C, N) propagated online cells of one view,
    x_key (B, C, N) momentum cells of the other, positive (B, N, N) bool. Per image, -2 x the mean cosine over its
    positive pairs (0 for an image without any), averaged over the batch: PixPro's regression loss."""
    cos = torch.einsum("bci,bcj->bij", F.normalize(y, dim=1), F.normalize(x_key.detach(), dim=1))
    pos = positive.float()
    return (-2 * (cos * pos).sum((1, 2)) / (pos.sum((1, 2)) + 1e-6)).mean()


def pixpro_loss(y1: torch.Tensor, y2: torch.Tensor, k1: torch.Tensor, k2: torch.Tensor,
                positive12: torch.Tensor) -> torch.Tensor:
    """Both directions summed, as in PixPro's code: y1 against k2 on A(1, 2), y2 against k1 on A(2, 1)."""
    return (consistency(y1.flatten(2), k2.flatten(2), positive12)
            + consistency(y2.flatten(2), k1.flatten(2), positive12.transpose(1, 2)))
