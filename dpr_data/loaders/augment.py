"""The photometric half of the pretraining augmentations, batched in torch on the training device.

With `pretrain_loader(..., augment="device")` the CPU loader only decodes, crops, resizes, flips and pools
depth; each view comes as uint8 with its drawn parameters (`aug1`, `aug2`: see pretrain.AUG_FIELDS), and

    batch = PhotometricAugment()(batch)      # view1/view2 -> float32, ImageNet-normalised, on their device

applies colour jitter (brightness, contrast, saturation and hue: one colour matrix per view, or torchvision's
clamped steps with hue through HSV, as each view's `hsv` parameter says), grayscale, Gaussian blur and solarize
exactly as the loader-side path orders them. Move the batch to the GPU first to run it there.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .pretrain import GRAY, MEAN, RGB_OF_YIQ, STD, YIQ, blur_kernel_size


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)


def _hue_shift(x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """RGB (B, 3, H, W) in [0, 1] -> HSV, hue += h (turns), -> RGB."""
    r, g, b = x.unbind(1)
    maxc, _ = x.max(1)
    minc, _ = x.min(1)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    dc = delta.clamp_min(1e-12)
    hue = torch.where(maxc == r, (g - b) / dc, torch.where(maxc == g, 2.0 + (b - r) / dc, 4.0 + (r - g) / dc))
    hue = torch.where(delta > 0, (hue / 6.0) % 1.0, torch.zeros_like(hue))
    hue = (hue + h.view(-1, 1, 1)) % 1.0
    v = maxc
    i = torch.floor(hue * 6.0)
    f = hue * 6.0 - i
    i = i.long() % 6
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    rgb = torch.stack([
        torch.stack([v, q, p, p, t, v], 1), torch.stack([t, v, v, q, p, p], 1), torch.stack([p, p, t, v, v, q], 1),
    ], 1)  # (B, 3, 6, H, W)
    return rgb.gather(2, i[:, None, None].expand(-1, 3, 1, -1, -1)).squeeze(2)


def _blur(x: torch.Tensor, sigma: torch.Tensor, k: int) -> torch.Tensor:
    B, C, H, W = x.shape
    r = torch.arange(k, device=x.device, dtype=x.dtype) - k // 2
    kern = torch.exp(-(r[None] ** 2) / (2 * sigma[:, None].to(x.dtype) ** 2))
    kern = (kern / kern.sum(1, keepdim=True)).repeat_interleave(C, 0)  # (B*C, k)
    y = F.pad(x.reshape(1, B * C, H, W), (k // 2, k // 2, k // 2, k // 2), mode="reflect")
    y = F.conv2d(y, kern[:, None, :, None], groups=B * C)
    y = F.conv2d(y, kern[:, None, None, :], groups=B * C)
    return y.reshape(B, C, H, W)


def _twist(x: torch.Tensor, b: torch.Tensor, c: torch.Tensor, s: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """pretrain.twist_matrix, batched: (B, 3, H, W) in [0, 1] -> the colour-jittered views, clamped once."""
    t = -2.0 * torch.pi * h.double()
    cos, sin = torch.cos(t) * s.double(), torch.sin(t) * s.double()
    m = torch.zeros(len(x), 3, 3, dtype=torch.float64, device=x.device)
    m[:, 0, 0] = 1.0
    m[:, 1, 1], m[:, 1, 2], m[:, 2, 1], m[:, 2, 2] = cos, -sin, sin, cos
    yiq, rgb = (torch.as_tensor(a, device=x.device) for a in (YIQ, RGB_OF_YIQ))
    mat = ((b * c).double().view(-1, 1, 1) * (rgb @ m @ yiq)).to(x.dtype)
    off = (1.0 - c) * b * (x.mean((2, 3)) @ torch.as_tensor(GRAY, device=x.device, dtype=x.dtype))
    return (torch.einsum("bij,bjhw->bihw", mat, x) + off.view(-1, 1, 1, 1)).clamp(0, 1)


def _hsv_steps(x: torch.Tensor, b: torch.Tensor, c: torch.Tensor, s: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    col = lambda v: v.view(-1, 1, 1, 1)  # noqa: E731
    y = (x * col(b)).clamp(0, 1)
    m = _gray(y).mean((2, 3), keepdim=True)
    y = ((y - m) * col(c) + m).clamp(0, 1)
    g = _gray(y)
    y = (g + (y - g) * col(s)).clamp(0, 1)
    return _hue_shift(y, h)


def photometric(views: torch.Tensor, aug: torch.Tensor) -> torch.Tensor:
    """(B, 3, R, R) uint8 views and (B, 10) parameters (pretrain.AUG_FIELDS) -> float32, ImageNet-normalised."""
    x = views.float() / 255.0
    aug = aug.to(x.device, x.dtype)
    jit, b, c, s, h, gray, blur, sigma, sol, hsv = aug.unbind(1)
    col = lambda v: v.view(-1, 1, 1, 1)  # noqa: E731
    y = _twist(x, b, c, s, h)
    if (hsv > 0.5).any():
        y = torch.where(col(hsv) > 0.5, _hsv_steps(x, b, c, s, h), y)
    x = torch.where(col(jit) > 0.5, y, x)
    x = torch.where(col(gray) > 0.5, _gray(x).expand_as(x), x)
    if (blur > 0.5).any():
        x = torch.where(col(blur) > 0.5, _blur(x, sigma.clamp_min(1e-3), blur_kernel_size(x.shape[-1])), x)
    x = torch.where((col(sol) > 0.5) & (x >= 0.5), 1.0 - x, x)
    return imagenet_normalize(x)


def imagenet_normalize(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W): uint8 0..255, or float in [0, 1] -> float32, ImageNet-normalised."""
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    mean = torch.as_tensor(MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.as_tensor(STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


class PhotometricAugment(torch.nn.Module):
    """Finishes a batch from `pretrain_loader(..., augment="device")` in place: view1/view2 become float32."""

    def forward(self, batch: dict) -> dict:
        for i in (1, 2):
            batch[f"view{i}"] = photometric(batch[f"view{i}"], batch.pop(f"aug{i}"))
        return batch
