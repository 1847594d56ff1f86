"""The device half of `pretrain_loader(..., augment="device-decode")`: JPEG decode, crops, flips, depth
pooling and the photometric augmentations, batched on the training device.

    loader = pretrain_loader(path, batch_size=1024, resolution=112, augment="device-decode")
    views = DeviceViews(112)
    for batch in loader:
        batch = views(batch, "cuda")      # view1/view2 (B, 3, R, R) float32, depth1/2, depth_valid1/2, coords1/2

FinishViews does the same for a batch of any augment mode (and of normalize=False), so a trainer can switch
modes with one flag.

On CUDA torchvision.io.decode_jpeg runs nvjpeg on the whole batch; on the CPU it is libjpeg-turbo (the same
library the CPU loader uses through OpenCV). Crops are resampled with roi_align (bilinear, adaptive sampling:
an area average when shrinking, as the CPU path's pyramid of area halvings approximates); depth is pooled exactly as pool_depth does
(mean of the valid pixels of each cell), from summed-area tables.
"""

from __future__ import annotations

import logging

import torch
from torchvision.io import ImageReadMode, decode_jpeg
from torchvision.ops import roi_align

from ..shards.decode import DecodeError
from .augment import PhotometricAugment, imagenet_normalize, photometric
from .cells import cell_windows

log = logging.getLogger(__name__)


def _window_edges(start: torch.Tensor, size: torch.Tensor, resolution: int, flip: torch.Tensor | None = None):
    """(B,) integer crop starts and sizes -> ((B, F), (B, F)) source-pixel spans [lo, hi) of each feature cell's
    window, in the view's cell order: cells.window_edges, batched (the same integers)."""
    lo, hi = (torch.tensor(x, device=start.device)[None] for x in cell_windows(resolution))
    n = size[:, None]
    a = torch.floor(lo * n.double() + 0.5).long()
    b = torch.minimum(torch.maximum(torch.floor(hi * n.double() + 0.5).long(), a + 1), n)
    a = torch.minimum(a, b - 1)
    if flip is not None:
        a, b = torch.where(flip[:, None], n - b, a), torch.where(flip[:, None], n - a, b)
    return start[:, None] + a, start[:, None] + b


def pool_depth_boxes(depth: torch.Tensor, boxes: torch.Tensor, flip: torch.Tensor, resolution: int):
    """depth (B, H, W) metres (0 = invalid), boxes (B, 4) int (x0, y0, cw, ch) of crops resized to `resolution`,
    flip (B,) bool -> (B, 1, F, F) mean of the valid pixels of each feature cell's window, and (B, 1, F, F)
    validity: what DepthPooler.pool gives on the CPU."""
    valid = depth > 0
    b = torch.arange(len(depth), device=depth.device)

    def table(x: torch.Tensor) -> torch.Tensor:  # summed-area table with a zero row and column in front
        return torch.nn.functional.pad(x.cumsum(1).cumsum(2), (1, 0, 1, 0))

    sums, counts = table(torch.where(valid, depth, 0).double()), table(valid.double())
    r0, r1 = _window_edges(boxes[:, 1], boxes[:, 3], resolution)  # (B, F)
    c0, c1 = _window_edges(boxes[:, 0], boxes[:, 2], resolution, flip)

    def cells(t: torch.Tensor) -> torch.Tensor:
        g = lambda r, c: t[b[:, None, None], r[:, :, None], c[:, None, :]]  # noqa: E731
        return g(r1, c1) - g(r0, c1) - g(r1, c0) + g(r0, c0)  # (B, F, F)

    s, n = cells(sums), cells(counts)
    ok = n > 0
    pooled = torch.where(ok, s / n.clamp_min(1), torch.zeros_like(s)).float()
    return pooled[:, None], ok[:, None]


def depth_ranges(depth: torch.Tensor) -> torch.Tensor:
    """(B, H, W) metres, 0 = invalid -> (B, 2) least and greatest valid depth of each frame ((0, 0) if none)."""
    valid = depth > 0
    lo = torch.where(valid, depth, torch.full_like(depth, float("inf"))).flatten(1).amin(1)
    hi = depth.flatten(1).amax(1)
    return torch.stack([torch.where(torch.isfinite(lo), lo, torch.zeros_like(lo)), hi], 1).float()


def crop_views(frames: torch.Tensor, boxes: torch.Tensor, flip: torch.Tensor, resolution: int) -> torch.Tensor:
    """frames (B, 3, H, W) uint8, boxes (B, 4) (x0, y0, cw, ch) -> (B, 3, R, R) uint8 crops, flipped where asked."""
    b = torch.arange(len(frames), device=frames.device, dtype=torch.float32)
    x0, y0, cw, ch = boxes.float().unbind(1)
    rois = torch.stack([b, x0, y0, x0 + cw, y0 + ch], 1)
    out = roi_align(frames.float(), rois, output_size=resolution, spatial_scale=1.0, sampling_ratio=-1, aligned=True)
    out = torch.where(flip[:, None, None, None], out.flip(-1), out)
    return out.round().clamp(0, 255).to(torch.uint8)


class DeviceViews(torch.nn.Module):
    """Finishes an augment="device-decode" batch on `device` (in place; returns it)."""

    def __init__(self, resolution: int):
        super().__init__()
        self.resolution = resolution
        self.errors = 0  # samples dropped because their JPEG did not decode (the batch shrinks by as many)

    def forward(self, batch: dict, device: str | torch.device = "cpu") -> dict:
        device = torch.device(device)
        jpegs, depth_raw = batch.pop("jpeg"), batch.pop("depth_raw")
        size = tuple(depth_raw.shape[1:])
        try:
            frames = decode_jpeg(jpegs, mode=ImageReadMode.RGB, device=device)
        except RuntimeError:  # one bad frame fails the batch call: decode one by one, drop the bad ones
            frames = []
            for j in jpegs:
                try:
                    frames.append(decode_jpeg(j, mode=ImageReadMode.RGB, device=device))
                except RuntimeError:
                    frames.append(None)
        keep = [f is not None and tuple(f.shape[1:]) == size for f in frames]
        if not all(keep):
            bad = [k for k, ok in zip(batch["key"], keep) if not ok]
            log.warning("skipped %d sample(s) whose JPEG does not decode to the depth's %s: %s", len(bad), size, bad)
            self.errors += len(bad)
            if not any(keep):
                raise DecodeError(f"no JPEG of the batch decodes ({', '.join(bad[:3])}...)")
            idx = torch.tensor([i for i, ok in enumerate(keep) if ok])
            frames = [f for f, ok in zip(frames, keep) if ok]
            depth_raw = depth_raw[idx]
            batch = {k: ([x for x, ok in zip(v, keep) if ok] if isinstance(v, list) else v[idx])
                     for k, v in batch.items()}
        depth_raw = depth_raw.to(device)
        frames = torch.stack(frames)
        depth = depth_raw.float() * batch.pop("depth_unit").to(device).view(-1, 1, 1)
        batch["depth_range"] = depth_ranges(depth)
        for i in (1, 2):
            boxes, flip = batch.pop(f"box{i}").to(device), batch.pop(f"flip{i}").to(device)
            views = crop_views(frames, boxes, flip, self.resolution)
            batch[f"view{i}"] = photometric(views, batch.pop(f"aug{i}").to(device))
            batch[f"depth{i}"], batch[f"depth_valid{i}"] = pool_depth_boxes(depth, boxes, flip, self.resolution)
            batch[f"coords{i}"] = batch[f"coords{i}"].to(device)
        return batch


class FinishViews(torch.nn.Module):
    """The device half of every pretrain_loader mode: a batch as the loader yields it -> the module doc's batch
    (view1/view2 float32 ImageNet-normalised, depth, validity, coords), every tensor on `device`.

    augment="device-decode" batches go through DeviceViews(resolution), augment="device" ones through
    PhotometricAugment; uint8 views (augment="loader", normalize=False: 4x fewer bytes to copy) are normalised
    there; finished float32 views only move."""

    def __init__(self):
        super().__init__()
        self.views = DeviceViews(0)
        self.photometric = PhotometricAugment()

    @property
    def errors(self) -> int:
        return self.views.errors

    def forward(self, batch: dict, device: str | torch.device, resolution: int) -> dict:
        device = torch.device(device)
        if "jpeg" in batch:
            self.views.resolution = resolution
            batch = self.views(batch, device)
        batch = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        if "aug1" in batch:
            return self.photometric(batch)
        for i in (1, 2):
            if batch[f"view{i}"].dtype == torch.uint8:
                batch[f"view{i}"] = imagenet_normalize(batch[f"view{i}"])
        return batch
