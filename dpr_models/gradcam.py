"""Grad-CAM of a pretrained encoder on ScanNet frames (the DPR paper's Fig. 4): where does it look?

The encoder is self-supervised, so there is no class score to explain. We use the usual label-free target:
the L2 norm of the spatially pooled final feature map,

    A = encoder(x)                     (B, 512, h, w), layer4's output (after its ReLU, so A >= 0)
    score = || mean_hw A ||_2          one scalar per image
    w_c = mean_hw d score / d A_c      Grad-CAM's channel weights
    cam = ReLU(sum_c w_c A_c)          (B, h, w), upsampled bilinearly to the image, min-max scaled to [0, 1]

For this score w_c is proportional to the pooled feature itself, so the CAM is each cell's agreement (dot
product) with the image's global feature: the regions that dominate the representation. (With the plain sum
as the score every channel would weigh the same and the CAM would be the channel-mean activation.) The score
depends on the network only through A, so its gradient w.r.t. A needs no backward pass through the backbone.

Frames are read through dpr_data.loaders only: RGB and depth (uint16 millimetres) of each sample, centre-
cropped to a square and resized to --resolution. Each output PNG stacks rows of
[RGB | Grad-CAM overlay (jet, alpha 0.5) | depth (turbo, per-frame range of the valid pixels; black = invalid)].
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from matplotlib import colormaps

from dpr_data.loaders import ShardLoader, decode_jpeg, decode_member, frame_members

from .devices import resolve_device
from .encoders import resnet18_encoder, resolve_encoder_weights
from .gradcam_config import GradcamConfig

log = logging.getLogger(__name__)

MEAN = np.array([0.485, 0.456, 0.406], np.float32)  # ImageNet statistics, as the pretraining loader uses
STD = np.array([0.229, 0.224, 0.225], np.float32)
ALPHA = 0.5  # weight of the CAM's colour in the overlay
ENCODER_FILE = "encoder.safetensors"


def gradcam_maps(encoder: torch.nn.Module, images: torch.Tensor) -> torch.Tensor:
    """Label-free Grad-CAM (see the module doc): images (B, 3, H, W) float, ImageNet-normalised ->
    (B, H, W) float32 in [0, 1], each map min-max scaled (all zeros where the CAM is zero everywhere).

    `encoder` maps (B, 3, H, W) to a (B, C, h, w) feature map; it runs in eval mode (BatchNorm on its running
    statistics, so each image's map is independent of the batch) and is left in the mode it came in."""
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.no_grad():
            feats = encoder(images).float()
    finally:
        encoder.train(was_training)
    feats = feats.detach().requires_grad_(True)
    with torch.enable_grad():  # also when the caller is in no_grad / inference mode
        score = torch.linalg.vector_norm(feats.mean(dim=(2, 3)), dim=1)  # (B,)
        (grads,) = torch.autograd.grad(score.sum(), feats)  # images are independent: the sum gives each its own
    weights = grads.mean(dim=(2, 3), keepdim=True)  # (B, C, 1, 1)
    cam = F.relu((weights * feats.detach()).sum(dim=1, keepdim=True))
    cam = F.interpolate(cam, size=images.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
    lo = cam.amin(dim=(1, 2), keepdim=True)
    span = cam.amax(dim=(1, 2), keepdim=True) - lo
    return torch.where(span > 0, (cam - lo) / span.clamp_min(1e-12), torch.zeros_like(cam)).clamp(0, 1)


def _square(img: np.ndarray, resolution: int, interpolation: int) -> np.ndarray:
    """Centre crop to a square, then resize to resolution x resolution."""
    h, w = img.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    return cv2.resize(img[y0:y0 + s, x0:x0 + s], (resolution, resolution), interpolation=interpolation)


class FrameTransform:
    """One build-scannet sample -> its key, RGB (R, R, 3) uint8 and depth (R, R) float32 metres (0 = invalid)."""

    def __init__(self, resolution: int):
        self.resolution = resolution

    def __call__(self, key: str, members: dict[str, bytes], rng: np.random.Generator) -> dict:
        depth_ext = frame_members(members)
        raw = decode_member(depth_ext, members[depth_ext])  # uint16, depth_unit metres per step
        rgb = decode_jpeg(members["jpg"], size=raw.shape)  # refused unless on the depth's grid
        unit = float(decode_member("json", members["json"]).get("depth_unit", 0.001))
        interp = cv2.INTER_AREA if min(rgb.shape[:2]) > self.resolution else cv2.INTER_LINEAR
        # nearest for depth: interpolating across an invalid (0) pixel would invent depths
        depth = _square(raw, self.resolution, cv2.INTER_NEAREST).astype(np.float32) * unit
        return {"key": key, "rgb": _square(rgb, self.resolution, interp), "depth": depth}


def collate(samples: list[dict]) -> dict:
    """-> key (list of B), rgb (B, R, R, 3) uint8 and depth (B, R, R) float32 metres, as tensors."""
    return {"key": [s["key"] for s in samples], "rgb": torch.from_numpy(np.stack([s["rgb"] for s in samples])),
            "depth": torch.from_numpy(np.stack([s["depth"] for s in samples]))}


def read_frames(data: Path, split: str, num_frames: int, resolution: int, seed: int) -> list[dict]:
    """Up to num_frames samples of `split`, drawn in the loader's seeded order: dicts of key, rgb (R, R, 3)
    uint8 and depth (R, R) float32 metres (numpy)."""
    data = Path(data)
    if not (data / "manifest.json").is_file():
        raise ValueError(f"{data}: not a build-scannet output (no manifest.json)")
    loader = ShardLoader(data, split, FrameTransform(resolution), collate, batch_size=1, seed=seed, num_workers=0,
                         kind="scannet")
    frames: list[dict] = []
    for batch in loader:
        frames.extend({"key": k, "rgb": r.numpy(), "depth": d.numpy()}
                      for k, r, d in zip(batch["key"], batch["rgb"], batch["depth"]))
        if len(frames) >= num_frames:
            break
    if len(frames) < num_frames:
        log.warning("%s: split %s has %d frames, showing all of them", data, split, len(frames))
    return frames[:num_frames]


def _colorize(values: np.ndarray, cmap: str) -> np.ndarray:
    """(H, W) floats in [0, 1] -> (H, W, 3) uint8 RGB."""
    return (colormaps[cmap](np.clip(values, 0, 1))[..., :3] * 255).round().astype(np.uint8)


def depth_panel(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8: turbo over the frame's valid range (near = blue), invalid black."""
    valid = depth_m > 0
    if not valid.any():
        return np.zeros((*depth_m.shape, 3), np.uint8)
    lo, hi = float(depth_m[valid].min()), float(depth_m[valid].max())
    panel = _colorize((depth_m - lo) / max(hi - lo, 1e-6), "turbo")
    panel[~valid] = 0
    return panel


def frame_row(rgb: np.ndarray, cam: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """[RGB | CAM overlay | depth], (R, 3R, 3) uint8, from rgb (R, R, 3) uint8, cam (R, R) in [0, 1], depth metres."""
    overlay = ((1 - ALPHA) * rgb + ALPHA * _colorize(cam, "jet")).round().astype(np.uint8)
    return np.concatenate([rgb, overlay, depth_panel(depth_m)], axis=1)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp.png")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the PNG")
    os.replace(tmp, path)


def run_gradcam(cfg: GradcamConfig) -> list[Path]:
    """Grad-CAM grids of cfg.num_frames frames into cfg.out (gradcam-000.png, ...) and cfg.out/gradcam.json;
    returns the PNG paths. A missing encoder or a data folder that is not a build raises ValueError."""
    weights = resolve_encoder_weights(cfg.encoder)
    frames = read_frames(cfg.data, cfg.split, cfg.num_frames, cfg.resolution, cfg.seed)
    device = resolve_device(cfg.device)
    encoder = resnet18_encoder(weights=weights).to(device)
    images = np.stack([f["rgb"] for f in frames]).astype(np.float32) / 255.0
    x = torch.from_numpy(((images - MEAN) / STD).transpose(0, 3, 1, 2).copy()).to(device)
    cams = torch.cat([gradcam_maps(encoder, xb) for xb in x.split(cfg.frames_per_png)]).cpu().numpy()

    cfg.out.mkdir(parents=True, exist_ok=True)
    pngs: list[Path] = []
    for start in range(0, len(frames), cfg.frames_per_png):
        rows = [frame_row(f["rgb"], cams[start + i], f["depth"])
                for i, f in enumerate(frames[start:start + cfg.frames_per_png])]
        path = cfg.out / f"gradcam-{start // cfg.frames_per_png:03d}.png"
        _write_png(path, np.concatenate(rows, axis=0))
        pngs.append(path)
    record = {
        "encoder": str(weights.resolve()),
        "config": cfg.to_json(),
        "target": "L2 norm of the spatially pooled layer4 map; CAM min-max scaled per frame",
        "columns": ["rgb", "gradcam_overlay_jet_alpha0.5", "depth_turbo_per_frame_range"],
        "pngs": {p.name: [f["key"] for f in frames[i * cfg.frames_per_png:(i + 1) * cfg.frames_per_png]]
                 for i, p in enumerate(pngs)},
        "keys": [f["key"] for f in frames],
    }
    tmp = cfg.out / ".gradcam.json.tmp"
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    os.replace(tmp, cfg.out / "gradcam.json")
    log.info("wrote %d Grad-CAM grid(s) to %s", len(pngs), cfg.out)
    return pngs
