"""The pretraining stream: two augmented crops of one ScanNet frame, with their boxes and pooled depth.

Per batch (B samples, resolution R, feature map F = ceil(R / 32) for ResNet18: 4 at 112, 7 at 224):
  view1, view2              (B, 3, R, R) float32, ImageNet-normalised
  coords1, coords2          (B, 4) float32 crop boxes (x0, y0, x1, y1) in normalised source coordinates;
                            a flipped view has x0 and x1 swapped (PixPro's convention)
  depth1, depth2            (B, 1, F, F) float32 metres: each cell the mean of the VALID pixels it covers,
                            same crop and flip as its view; 0 where a cell has none
  depth_valid1, depth_valid2  (B, 1, F, F) bool
  depth_range               (B, 2) float32 metres: the least and greatest valid depth of the whole frame
Cells: cell (i, j) of a view is where the encoder's cell is (cells.py: centred on view pixel 32 i, not at
(i + 0.5) R / F), and its depth is pooled over the 32-pixel window around that centre.
Augmentations (BYOL / PixPro recipe): random resized crop (scale configurable), horizontal flip p=0.5,
colour jitter (0.4, 0.4, 0.2, 0.1) p=0.8 in a fixed order, grayscale p=0.2, Gaussian blur (view 1 p=1.0,
view 2 p=0.1, sigma in [0.1, 2]), solarize (view 2 p=0.2). RGB and depth share the pixel grid (build-scannet
aligned them), so one box serves both. This loader-side path runs on uint8 with OpenCV lookup tables, each step
rounded as torchvision rounds uint8 images (about 3x faster than float32); augment.PhotometricAugment is the
float32 version of the same steps (the two agree to under a grey level on average; tested).
"""

from __future__ import annotations

import math
import os
import time
from collections import defaultdict
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..shards.decode import DecodeError, decode_member, frame_members
from .cells import feature_cells, window_edges
from .stream import ShardLoader

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
AUG_FIELDS = ("jitter", "brightness", "contrast", "saturation", "hue", "gray", "blur", "sigma", "solarize")


@dataclass(frozen=True)
class ViewAugment:
    blur_p: float
    solarize_p: float
    flip_p: float = 0.5
    jitter_p: float = 0.8
    gray_p: float = 0.2
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1


VIEW1 = ViewAugment(blur_p=1.0, solarize_p=0.0)
VIEW2 = ViewAugment(blur_p=0.1, solarize_p=0.2)


def crop_box(h: int, w: int, rng: np.random.Generator, scale=(0.08, 1.0), ratio=(3 / 4, 4 / 3)) -> tuple[int, int, int, int]:
    """torchvision's RandomResizedCrop box (x0, y0, cw, ch) in pixels."""
    area = h * w
    for _ in range(10):
        target = area * rng.uniform(*scale)
        ar = math.exp(rng.uniform(math.log(ratio[0]), math.log(ratio[1])))
        cw, ch = int(round(math.sqrt(target * ar))), int(round(math.sqrt(target / ar)))
        if 0 < cw <= w and 0 < ch <= h:
            return int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1)), cw, ch
    in_ratio = w / h
    if in_ratio < ratio[0]:
        cw, ch = w, int(round(w / ratio[0]))
    elif in_ratio > ratio[1]:
        cw, ch = int(round(h * ratio[1])), h
    else:
        cw, ch = w, h
    return (w - cw) // 2, (h - ch) // 2, cw, ch


class Stages:
    """Seconds per named stage of the transform, summed over the samples it was given to (bench-loader's
    profile: `PretrainTransform(..., stages=Stages())`); without one the transform times nothing."""

    def __init__(self) -> None:
        self.seconds: defaultdict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t


def _untimed(name: str):
    return nullcontext()


class DepthPooler:
    """Summed-area tables of one depth frame ((H, W) uint16 raw or float metres, 0 = invalid), built once and
    shared by both views: any box, flipped or not, pools in O(f^2) (the same cells as device.pool_depth_boxes).
    It also knows the frame's valid depth range (`depth_range`, metres), which DPR's depth mask normalises by."""

    def __init__(self, depth: np.ndarray, unit: float = 1.0):
        self.shape, self.unit = depth.shape, unit
        self.sums = cv2.integral(depth, sdepth=cv2.CV_64F)  # (H + 1, W + 1), exact for uint16 sums
        valid = (depth > 0).view(np.uint8)
        self.counts = cv2.integral(valid)
        lo, hi, _, _ = cv2.minMaxLoc(depth, mask=valid)  # over the valid pixels; (0, 0) when there are none
        self.depth_range = np.array([lo, hi], np.float32) * np.float32(unit)

    def pool(self, box: tuple[int, int, int, int], flip: bool, resolution: int) -> tuple[np.ndarray, np.ndarray]:
        """(x0, y0, cw, ch) of a crop resized to `resolution` (and mirrored after, if `flip`) -> (F, F) mean of the
        valid pixels of each feature cell's window (cells.window_edges: the stride-wide span around where the
        encoder's cell is centred), in the view's cell order, in metres, and each cell's validity."""
        x0, y0, cw, ch = box
        r0, r1 = window_edges(y0, ch, resolution)
        c0, c1 = window_edges(x0, cw, resolution, flip)

        def cells(t: np.ndarray) -> np.ndarray:
            return t[r1][:, c1] - t[r0][:, c1] - t[r1][:, c0] + t[r0][:, c0]

        s, n = cells(self.sums), cells(self.counts)
        ok = n > 0
        return np.where(ok, s * self.unit / np.maximum(n, 1), 0.0).astype(np.float32), ok


def pool_depth(depth_m: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) metres, 0 = invalid, seen as one view resized to `resolution` -> (F, F) mean of the valid pixels of
    each feature cell's window (cells.window_edges), and the cells' validity."""
    h, w = depth_m.shape
    return DepthPooler(np.ascontiguousarray(depth_m, np.float32)).pool((0, 0, w, h), False, resolution)


_LEVELS = np.arange(256, dtype=np.float32)
_HUE_LUT = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 3, axis=2)  # (1, 256, 3): H, S, V identity


def _lut8(values: np.ndarray) -> np.ndarray:
    return np.clip(values, 0, 255).round().astype(np.uint8)


def _gray3(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)


def _jitter(img: np.ndarray, b: float, c: float, s: float, h: float) -> np.ndarray:
    """img: (R, R, 3) uint8 RGB; brightness, contrast, saturation factors, hue shift in turns; torchvision's
    formulas in a fixed order, each step rounded to uint8 (as torchvision does on uint8 images)."""
    img = cv2.LUT(img, _lut8(_LEVELS * b))
    r, g, bl, _ = cv2.mean(img)
    m = 0.299 * r + 0.587 * g + 0.114 * bl  # the mean of the grayscale image
    img = cv2.LUT(img, _lut8((_LEVELS - m) * c + m))
    img = cv2.addWeighted(img, float(s), _gray3(img), float(1.0 - s), 0.0)  # saturating: the clamp
    lut = _HUE_LUT.copy()
    lut[0, :, 0] = (np.arange(256) + int(round(256 * h))) % 256  # HSV_FULL: hue in 1/256 turns, wrapping
    return cv2.cvtColor(cv2.LUT(cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL), lut), cv2.COLOR_HSV2RGB_FULL)


def _gaussian(img: np.ndarray, sigma: float, k: int) -> np.ndarray:
    """torchvision's GaussianBlur(k, sigma) on uint8, reflect padding; taps beyond 4 sigma (weights under
    exp(-8) of the centre, under 1e-4 of the mass together) are left out, which halves the work at sigma ~1."""
    r = min(k // 2, math.ceil(4.0 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    kern = np.exp(-(x ** 2) / (2.0 * sigma ** 2))
    kern = (kern / kern.sum()).astype(np.float32)
    return cv2.sepFilter2D(img, -1, kern, kern, borderType=cv2.BORDER_REFLECT_101)


def _finish(img: np.ndarray, solarize: bool, normalize: bool) -> np.ndarray:
    """uint8 (R, R, 3) -> (3, R, R), solarized (x >= 0.5 -> 1 - x) and, with `normalize`, float32
    ImageNet-normalised on the way: one per-channel lookup table."""
    v = _LEVELS / 255.0
    if solarize:
        v = np.where(_LEVELS >= 128, 1.0 - v, v)  # 128/255 is the first level >= 0.5
    if normalize:
        img = cv2.LUT(img, ((v[:, None] - MEAN) / STD).astype(np.float32)[None])
    elif solarize:
        img = cv2.LUT(img, _lut8(v * 255.0))
    return np.ascontiguousarray(img.transpose(2, 0, 1))


def blur_kernel_size(resolution: int) -> int:
    return int(0.1 * resolution) | 1


def photometric_params(a: ViewAugment, rng: np.random.Generator) -> np.ndarray:
    """Draw one view's photometric augmentation: [jitter?, brightness, contrast, saturation, hue, gray?,
    blur?, sigma, solarize?] (float32), in the order the loader itself would apply them."""
    jitter = rng.random() < a.jitter_p
    b, c, s, h = (rng.uniform(1 - a.brightness, 1 + a.brightness), rng.uniform(1 - a.contrast, 1 + a.contrast),
                  rng.uniform(1 - a.saturation, 1 + a.saturation), rng.uniform(-a.hue, a.hue))
    gray = rng.random() < a.gray_p
    blur = rng.random() < a.blur_p
    sigma = rng.uniform(0.1, 2.0)
    sol = rng.random() < a.solarize_p
    return np.array([jitter, b, c, s, h, gray, blur, sigma, sol], np.float32)


def photometric_u8(img: np.ndarray, p: np.ndarray, normalize: bool = True) -> np.ndarray:
    """One view's photometric half on the CPU: (R, R, 3) uint8 RGB and its parameters (photometric_params)
    -> (3, R, R) float32, ImageNet-normalised (uint8 with normalize=False). augment.photometric is the batched
    float32 twin."""
    img = np.ascontiguousarray(img)
    if p[0]:
        img = _jitter(img, *p[1:5])
    if p[5]:
        img = _gray3(img)
    if p[6]:
        img = _gaussian(img, float(p[7]), blur_kernel_size(img.shape[0]))
    return _finish(img, bool(p[8]), normalize)


def view_geometry(h: int, w: int, a: ViewAugment, resolution: int, rng: np.random.Generator, scale=(0.08, 1.0)):
    """Draw one view's crop box (x0, y0, cw, ch) in pixels (at least one pixel per feature cell), its flip and
    its normalised coords (x0, y0, x1, y1; x0 and x1 swapped when flipped)."""
    x0, y0, cw, ch = crop_box(h, w, rng, scale)
    f = feature_cells(resolution)  # ResNet18 rounds up: 112 -> 4, 224 -> 7
    cw, ch = max(cw, f), max(ch, f)
    x0, y0 = min(x0, w - cw), min(y0, h - ch)
    coords = np.array([x0 / w, y0 / h, (x0 + cw) / w, (y0 + ch) / h], np.float32)
    flip = bool(rng.random() < a.flip_p)
    return (x0, y0, cw, ch), flip, (coords[[2, 1, 0, 3]] if flip else coords)


def augment_view(rgb: np.ndarray, depth: np.ndarray | DepthPooler | None, a: ViewAugment, resolution: int,
                 rng: np.random.Generator, scale=(0.08, 1.0), on_device: bool = False,
                 normalize: bool = True, geometry: list | None = None, stage=_untimed) -> dict[str, np.ndarray]:
    """One view of a frame: rgb (H, W, 3) uint8 and its depth on the same grid (metres, or a DepthPooler).

    on_device: stop after the geometry (crop, resize, flip, depth pooling) and return the view as uint8
    with its drawn photometric parameters (`aug`), for PhotometricAugment to apply batched on the device.
    normalize=False: the augmented view stays uint8 (device.FinishViews normalises it). `geometry`: a list that
    receives (box, flip), for callers that map points into the view (the pair stream). `stage`: a Stages, to
    time the view's geometry, depth pooling and photometric half apart."""
    if depth is None:  # colour only (the pair stream, which matches cells through its own geometry)
        pooler, (h, w) = None, rgb.shape[:2]
    else:
        with stage("depth pooling"):
            pooler = depth if isinstance(depth, DepthPooler) else DepthPooler(np.ascontiguousarray(depth, np.float32))
        h, w = pooler.shape
    with stage("crop, resize, flip"):
        box, flip, coords = view_geometry(h, w, a, resolution, rng, scale)
        if geometry is not None:
            geometry.append((box, flip))
        x0, y0, cw, ch = box
        crop = rgb[y0:y0 + ch, x0:x0 + cw]
        # area averaging where a crop shrinks 2x or more; below that bilinear is within about a grey level of it
        # at a fifth of the cost (OpenCV's INTER_AREA is slow for non-integer factors)
        interp = cv2.INTER_AREA if max(cw, ch) >= 2 * resolution else cv2.INTER_LINEAR
        img8 = cv2.resize(crop, (resolution, resolution), interpolation=interp)
        if flip:
            img8 = cv2.flip(img8, 1)
    out = {"coords": coords}
    if pooler is not None:
        with stage("depth pooling"):
            pooled, valid = pooler.pool(box, flip, resolution)
        out.update(depth=pooled[None], depth_valid=valid[None])
    with stage("colour jitter, blur, normalise"):
        if on_device:
            return {"view": np.ascontiguousarray(img8.transpose(2, 0, 1)), **out, "aug": photometric_params(a, rng)}
        return {"view": photometric_u8(img8, photometric_params(a, rng), normalize), **out}


AUGMENT_MODES = ("loader", "device", "device-decode")


class PretrainTransform:
    """Decodes one build-scannet sample (jpg + depth.png or depth.npy.zst + json) into two views."""

    def __init__(self, resolution: int, scale=(0.08, 1.0), augment: str = "loader", normalize: bool = True,
                 stages: Stages | None = None):
        if augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {', '.join(AUGMENT_MODES)}, got {augment!r}")
        self.resolution, self.scale, self.augment = resolution, scale, augment
        self.on_device, self.normalize = augment == "device", normalize
        self.stage = stages if stages is not None else _untimed

    def _encoded(self, key: str, jpeg: bytes, raw: np.ndarray, unit: float, rng: np.random.Generator) -> dict:
        """augment="device-decode": the JPEG stays encoded; boxes, flips and parameters are drawn here, in the
        same order as the other modes, so one seed gives the same views in every mode."""
        if not (jpeg[:2] == b"\xff\xd8" and jpeg.rstrip(b"\x00")[-2:] == b"\xff\xd9"):
            raise DecodeError("undecodable jpg (no JPEG start/end markers)")  # skipped and counted here, not on the GPU
        h, w = raw.shape
        out = {"key": key, "jpeg": np.frombuffer(jpeg, np.uint8), "depth_raw": raw,
               "depth_unit": np.float32(unit)}
        for i, a in ((1, VIEW1), (2, VIEW2)):
            box, flip, coords = view_geometry(h, w, a, self.resolution, rng, self.scale)
            out.update({f"box{i}": np.array(box, np.int64), f"flip{i}": np.bool_(flip), f"coords{i}": coords,
                        f"aug{i}": photometric_params(a, rng)})
        return out

    def __call__(self, key: str, members: dict[str, bytes], rng: np.random.Generator) -> dict:
        depth_ext = frame_members(members)
        stage = self.stage
        with stage("depth decode"):
            raw = decode_member(depth_ext, members[depth_ext])  # uint16 until here
        with stage("json"):
            unit = float(decode_member("json", members["json"]).get("depth_unit", 0.001))
        if self.augment == "device-decode":
            return self._encoded(key, members["jpg"], raw, unit, rng)
        with stage("jpeg decode"):
            rgb = decode_member("jpg", members["jpg"])
        if raw.shape != rgb.shape[:2]:
            raise DecodeError(f"depth {raw.shape} and rgb {rgb.shape[:2]} differ in size")
        with stage("depth pooling"):
            depth = DepthPooler(raw, unit)
        v1 = augment_view(rgb, depth, VIEW1, self.resolution, rng, self.scale, self.on_device, self.normalize,
                          stage=stage)
        v2 = augment_view(rgb, depth, VIEW2, self.resolution, rng, self.scale, self.on_device, self.normalize,
                          stage=stage)
        return {"key": key, "depth_range": depth.depth_range, **{f"{k}1": v for k, v in v1.items()},
                **{f"{k}2": v for k, v in v2.items()}}


def collate(samples: list[dict]) -> dict:
    out = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0] if k not in ("key", "jpeg")}
    out["key"] = [s["key"] for s in samples]
    if "jpeg" in samples[0]:  # encoded frames of different lengths: a list, as torchvision.io.decode_jpeg takes
        out["jpeg"] = [torch.from_numpy(s["jpeg"].copy()) for s in samples]
    return out


def pretrain_loader(path: str | os.PathLike, split: str = "train", *, batch_size: int, resolution: int = 224,
                    seed: int = 0, num_workers: int = 0, scale=(0.08, 1.0), augment: str = "loader",
                    normalize: bool = True, **kwargs) -> ShardLoader:
    """A resumable, DDP-aware loader of two-view batches (see the module doc). `loader.transform.resolution`
    can be changed between epochs (the paper: 112 px for 90% of the epochs, then 224).

    augment="device": the loader does the geometry only and yields uint8 views plus `aug1`/`aug2` (B, 9)
    photometric parameters; `PhotometricAugment()(batch)` finishes them batched on the training device
    (about 4x less CPU per sample; see the README's loader benchmark).
    augment="device-decode": the loader decodes only the depth PNG and draws the views' boxes, flips and
    parameters; `DeviceViews(resolution)(batch, device)` (device.py) decodes the JPEGs there (nvjpeg on CUDA),
    crops, flips, pools depth and runs PhotometricAugment: the same views as augment="device" up to
    resampling (tested).
    normalize=False (augment="loader"): the fully augmented views come as uint8, a quarter of the bytes to
    collate, pin and send; `device.FinishViews` (which finishes any mode) normalises them on the device."""
    return ShardLoader(path, split, PretrainTransform(resolution, scale, augment, normalize), collate,
                       batch_size=batch_size, seed=seed, num_workers=num_workers, kind="scannet", **kwargs)
