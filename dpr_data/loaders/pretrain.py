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
colour jitter (0.4, 0.4, 0.2, 0.1) p=0.8, grayscale p=0.2, Gaussian blur (view 1 p=1.0, view 2 p=0.1, sigma in
[0.1, 2]), solarize (view 2 p=0.2). RGB and depth share the pixel grid (build-scannet aligned them), so one box
serves both. The colour jitter is one colour matrix per view (color="twist", the default: brightness, contrast,
saturation and a hue turn in YIQ, clamped once) or torchvision's clamped steps in a fixed order with hue through
HSV (color="hsv", each step rounded as torchvision rounds uint8 images). This loader-side path runs on uint8;
augment.PhotometricAugment is the float32 version of the same steps (the two agree to under a grey level on
average; tested).
"""

from __future__ import annotations

import math
import os
import time
from collections import defaultdict
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from ..shards.decode import DecodeError, decode_jpeg, decode_member, frame_members
from .cells import feature_cells, window_corners
from .stream import BatchBuffers, ShardLoader

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
AUG_FIELDS = ("jitter", "brightness", "contrast", "saturation", "hue", "gray", "blur", "sigma", "solarize", "hsv")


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
    color: str = "twist"  # the colour jitter: "twist" (one colour matrix) or "hsv" (torchvision's steps); COLOR_MODES


VIEW1 = ViewAugment(blur_p=1.0, solarize_p=0.0)
VIEW2 = ViewAugment(blur_p=0.1, solarize_p=0.2)


CROP_TRIES = 10  # torchvision's RandomResizedCrop tries this many boxes before falling back to a centre crop


def crop_box(h: int, w: int, u: np.ndarray, scale=(0.08, 1.0), ratio=(3 / 4, 4 / 3)) -> tuple[int, int, int, int]:
    """torchvision's RandomResizedCrop box (x0, y0, cw, ch) in pixels, from 2 CROP_TRIES + 2 uniforms in [0, 1):
    try i's area and log aspect ratio are u[i] and u[CROP_TRIES + i]; the first box that fits wins, placed by the
    last two."""
    t, area = CROP_TRIES, h * w
    lo, hi = math.log(ratio[0]), math.log(ratio[1])
    x, y = float(u[2 * t]), float(u[2 * t + 1])
    for i, (a, r) in enumerate(zip(u[:t].tolist(), u[t:2 * t].tolist())):
        target = area * (scale[0] + (scale[1] - scale[0]) * a)
        ar = math.exp(lo + (hi - lo) * r)
        cw, ch = int(round(math.sqrt(target * ar))), int(round(math.sqrt(target / ar)))
        if 0 < cw <= w and 0 < ch <= h:
            return min(int(x * (w - cw + 1)), w - cw), min(int(y * (h - ch + 1)), h - ch), cw, ch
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
        h, w = depth.shape
        if depth.dtype == np.uint16 and np.little_endian and depth.flags.c_contiguous and h * w < 2**23:
            # the low and high bytes as a 2-channel uint8 image (no copy): OpenCV's 8-bit integral into int32 is
            # twice as fast as uint16 into float64, and exact (255 * H * W < 2^31); recombined at the corners
            # (an int64 view of the two int32 channels packs them as low + 2^32 high: corner sums stay exact)
            self.sums = cv2.integral(depth.view(np.uint8).reshape(h, w, 2)).view(np.int64)[..., 0]
        else:
            self.sums = cv2.integral(depth, sdepth=cv2.CV_64F)  # (H + 1, W + 1), exact for uint16 sums
        valid = (depth > 0).view(np.uint8)
        self.counts = cv2.integral(valid)
        lo, hi, _, _ = cv2.minMaxLoc(depth, mask=valid)  # over the valid pixels; (0, 0) when there are none
        self.depth_range = np.array([lo, hi], np.float32) * np.float32(unit)

    def pool(self, box: tuple[int, int, int, int], flip: bool, resolution: int) -> tuple[np.ndarray, np.ndarray]:
        """(x0, y0, cw, ch) of a crop resized to `resolution` (and mirrored after, if `flip`) -> (F, F) mean of the
        valid pixels of each feature cell's window (cells.window_edges: the stride-wide span around where the
        encoder's cell is centred), in the view's cell order, in metres, and each cell's validity."""
        pooled, ok = self.pool_views([box], [flip], resolution)
        return pooled[0], ok[0]

    def pool_views(self, boxes: list, flips: list, resolution: int) -> tuple[np.ndarray, np.ndarray]:
        """`pool` for several views of the frame at once: (n, F, F) pooled depth and (n, F, F) validity."""
        rows = np.stack([window_corners(b[3], resolution) + b[1] for b in boxes])  # (n, 2F): every cell's corners
        cols = np.stack([window_corners(b[2], resolution, fl) + b[0] for b, fl in zip(boxes, flips)])
        f = rows.shape[1] // 2
        at = rows[:, :, None], cols[:, None, :]

        def cells(t: np.ndarray) -> np.ndarray:
            g = t[at]
            return g[:, f:, f:] - g[:, :f, f:] - g[:, f:, :f] + g[:, :f, :f]

        s, n = cells(self.sums), cells(self.counts)
        if s.dtype == np.int64:  # packed low and high byte sums (see __init__), each exact and non-negative
            s = (s & 0xFFFFFFFF) + ((s >> 32) << 8)
        ok = n > 0
        return (s * self.unit / np.maximum(n, 1)).astype(np.float32), ok  # invalid pixels are 0: s = 0 where n = 0


def pool_depth(depth_m: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) metres, 0 = invalid, seen as one view resized to `resolution` -> (F, F) mean of the valid pixels of
    each feature cell's window (cells.window_edges), and the cells' validity."""
    h, w = depth_m.shape
    return DepthPooler(np.ascontiguousarray(depth_m, np.float32)).pool((0, 0, w, h), False, resolution)


_LEVELS = np.arange(256, dtype=np.float32)
_HUE_LUT = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 3, axis=2)  # (1, 256, 3): H, S, V identity
GRAY = np.array([0.299, 0.587, 0.114])  # torchvision's rgb_to_grayscale weights: the Y of YIQ
YIQ = np.array([GRAY, [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])  # I and Q rows sum to 0: grey stays grey
RGB_OF_YIQ = np.linalg.inv(YIQ)
COLOR_MODES = ("twist", "hsv")


def _lut8(values: np.ndarray) -> np.ndarray:
    return np.clip(values, 0, 255).round().astype(np.uint8)


def _gray3(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)


_TWIST = (RGB_OF_YIQ[:, :1] @ YIQ[:1], RGB_OF_YIQ[:, 1:] @ YIQ[1:],  # grey; I and Q kept; I and Q turned a right
          RGB_OF_YIQ[:, 1:] @ np.array([[0.0, -1.0], [1.0, 0.0]]) @ YIQ[1:])  # angle: any turn is a blend of the two


def twist_matrix(b: float, c: float, s: float, h: float) -> np.ndarray:
    """The colour jitter as one linear map of RGB (3, 3), without its offset: brightness b, contrast c, saturation s
    and hue h (turns) as NVIDIA DALI's ColorTwist composes them. In YIQ coordinates brightness and contrast scale
    everything, saturation scales I and Q, and hue rotates (I, Q) (by -2 pi h, the direction HSV's hue turns:
    red to yellow to green); grey is fixed. The contrast offset, (1 - c) times the mean grey level after
    brightness, is added by the caller. Without the clamps between steps the four commute, so order is moot."""
    t = -2.0 * math.pi * float(h)
    grey, keep, turn = _TWIST
    return float(b) * float(c) * (grey + (float(s) * math.cos(t)) * keep + (float(s) * math.sin(t)) * turn)


def _twist(img: np.ndarray, b: float, c: float, s: float, h: float) -> np.ndarray:
    """img (R, R, 3) uint8 RGB -> the colour-jittered image in one pass (cv2.transform rounds and saturates once)."""
    r, g, bl, _ = cv2.mean(img)
    m = np.empty((3, 4))
    m[:, :3] = twist_matrix(b, c, s, h)
    m[:, 3] = (1.0 - float(c)) * float(b) * (0.299 * r + 0.587 * g + 0.114 * bl)  # contrast: towards the mean grey
    return cv2.transform(img, m)


def _jitter(img: np.ndarray, b: float, c: float, s: float, h: float) -> np.ndarray:
    """color="hsv": img (R, R, 3) uint8 RGB; brightness, contrast, saturation factors, hue shift in turns;
    torchvision's formulas in a fixed order, each step rounded to uint8 (as torchvision does on uint8 images)."""
    img = cv2.LUT(img, _lut8(_LEVELS * b))
    r, g, bl, _ = cv2.mean(img)
    m = 0.299 * r + 0.587 * g + 0.114 * bl  # the mean of the grayscale image
    img = cv2.LUT(img, _lut8((_LEVELS - m) * c + m))
    img = cv2.addWeighted(img, float(s), _gray3(img), float(1.0 - s), 0.0)  # saturating: the clamp
    lut = _HUE_LUT.copy()
    lut[0, :, 0] = (np.arange(256) + int(round(256 * h))) % 256  # HSV_FULL: hue in 1/256 turns, wrapping
    return cv2.cvtColor(cv2.LUT(cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL), lut), cv2.COLOR_HSV2RGB_FULL)


def _gaussian(img: np.ndarray, sigma: float, k: int, sx: float = 1.0, sy: float = 1.0) -> np.ndarray:
    """torchvision's GaussianBlur(k, sigma) on uint8, reflect padding; taps beyond 4 sigma (weights under
    exp(-8) of the centre, under 1e-4 of the mass together) are left out, which halves the work at sigma ~1.
    sx, sy: `img` is a crop of sx (sy) pixels per view pixel across (down), to be resized to the view after: the
    view's kernel (sigma and k in view pixels) in the crop's pixels."""

    def taps(s: float) -> np.ndarray:
        sig = sigma * s
        r = max(0, min(math.ceil((k // 2) * s), math.ceil(4.0 * sig)))
        x = np.arange(-r, r + 1, dtype=np.float64)
        kern = np.exp(-(x ** 2) / (2.0 * sig ** 2))
        return (kern / kern.sum()).astype(np.float32)

    kx = taps(sx)
    return cv2.sepFilter2D(img, -1, kx, kx if sy == sx else taps(sy), borderType=cv2.BORDER_REFLECT_101)


_NORMALISED = ((_LEVELS[:, None] / 255.0 - MEAN) / STD).T.astype(np.float32).copy()  # (3, 256)
_SOLARIZED = np.where(_LEVELS >= 128, 255.0 - _LEVELS, _LEVELS)  # 128/255 is the first level >= 0.5
_NORMALISED_SOLARIZED = ((_SOLARIZED[:, None] / 255.0 - MEAN) / STD).T.astype(np.float32).copy()
_SOLARIZE_LUT = _SOLARIZED.astype(np.uint8)


def planes(img: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (C, H, W), the same dtype: OpenCV's split into the planes of one array (10x a strided copy)."""
    out = np.empty((img.shape[2], *img.shape[:2]), img.dtype)
    cv2.split(img, list(out))
    return out


def _finish(img: np.ndarray, solarize: bool, normalize: bool) -> np.ndarray:
    """uint8 (R, R, 3) -> (3, R, R), solarized (x >= 0.5 -> 1 - x) and, with `normalize`, float32
    ImageNet-normalised on the way: a lookup table per colour plane."""
    if not normalize:
        return planes(cv2.LUT(img, _SOLARIZE_LUT) if solarize else img)
    luts = _NORMALISED_SOLARIZED if solarize else _NORMALISED
    out = np.empty((3, *img.shape[:2]), np.float32)
    for ch, plane in enumerate(cv2.split(img)):
        cv2.LUT(plane, luts[ch], dst=out[ch])
    return out


def blur_kernel_size(resolution: int) -> int:
    return int(0.1 * resolution) | 1


def photometric_params(a: ViewAugment, u: np.ndarray) -> np.ndarray:
    """One view's photometric augmentation from PHOTOMETRIC_DRAWS uniforms in [0, 1): [jitter?, brightness,
    contrast, saturation, hue, gray?, blur?, sigma, solarize?, hsv?] (float32, AUG_FIELDS), in the order the loader
    applies them; the last says which colour jitter (`a.color`: "twist", or "hsv")."""
    return np.array([u[0] < a.jitter_p, 1 - a.brightness + 2 * a.brightness * u[1], 1 - a.contrast + 2 * a.contrast * u[2],
                     1 - a.saturation + 2 * a.saturation * u[3], a.hue * (2 * u[4] - 1), u[5] < a.gray_p,
                     u[6] < a.blur_p, 0.1 + 1.9 * u[7], u[8] < a.solarize_p, a.color == "hsv"], np.float32)


PHOTOMETRIC_DRAWS = 9


def photometric_u8(img: np.ndarray, p: np.ndarray, normalize: bool = True) -> np.ndarray:
    """One view's photometric half on the CPU: (R, R, 3) uint8 RGB and its parameters (photometric_params)
    -> (3, R, R) float32, ImageNet-normalised (uint8 with normalize=False). augment.photometric is the batched
    float32 twin."""
    return _finish(photometric_colour(img, p, img.shape[0]), bool(p[8]), normalize)


def photometric_colour(img: np.ndarray, p: np.ndarray, resolution: int, sx: float = 1.0, sy: float = 1.0) -> np.ndarray:
    """photometric_u8's colour jitter, grayscale and blur (uint8 in, uint8 out; not solarize, which _finish
    applies), on a view of `resolution` px or, with sx/sy (crop pixels per view pixel), on the crop it is resized
    from after: the colour steps are per pixel and the blur is scaled to the crop (_gaussian), so a crop smaller
    than its view is jittered and blurred at its own size (render_view; within 0.5 grey levels on average of
    the view made the other way round: tests/dpr_data/loaders/test_pretrain.py)."""
    img = np.ascontiguousarray(img)
    if p[0]:
        img = (_jitter if p[9] else _twist)(img, *p[1:5])
    if p[5]:
        img = _gray3(img)
    if p[6]:
        img = _gaussian(img, float(p[7]), blur_kernel_size(resolution), sx, sy)
    return img


@dataclass(frozen=True)
class ViewDraw:
    """What one view drew: its crop box (x0, y0, cw, ch) in source pixels, flip, normalised coords, photometric
    parameters, and the reduction k (a power of two, `reduction`) its crop is cut at: the box is on multiples of k."""
    box: tuple[int, int, int, int]
    flip: bool
    coords: np.ndarray
    params: np.ndarray
    reduce: int = 1


def draw_view(h: int, w: int, a: ViewAugment, resolution: int, rng: np.random.Generator,
              scale=(0.08, 1.0)) -> ViewDraw:
    """One view's random draws, before any pixel is touched (so the JPEG can be decoded at the scale they allow),
    from one call to `rng` (as every augment mode draws them): the crop box (x0, y0, cw, ch) in pixels (at least
    one pixel per feature cell), its flip, its normalised coords (x0, y0, x1, y1; x0 and x1 swapped when flipped)
    and its photometric parameters."""
    t = 2 * CROP_TRIES + 2
    u = rng.random(t + 1 + PHOTOMETRIC_DRAWS)
    x0, y0, cw, ch = crop_box(h, w, u, scale)
    f = feature_cells(resolution)  # ResNet18 rounds up: 112 -> 4, 224 -> 7
    cw, ch = max(cw, f), max(ch, f)
    x0, y0 = min(x0, w - cw), min(y0, h - ch)
    k = reduction((x0, y0, cw, ch), resolution)
    x0, y0, cw, ch = on_level((x0, y0, cw, ch), k, h, w)
    flip = bool(u[t] < a.flip_p)
    x1, y1 = (x0 + cw) / w, (y0 + ch) / h
    coords = np.array([x1, y0 / h, x0 / w, y1] if flip else [x0 / w, y0 / h, x1, y1], np.float32)
    return ViewDraw((x0, y0, cw, ch), flip, coords, photometric_params(a, u[t + 1:]), k)


def reduction(box: tuple[int, int, int, int], resolution: int) -> int:
    """The power of two k <= 8 by which a crop is shrunk before it is resized to `resolution`: the largest with the
    crop's longer side >= k * resolution, so that side then shrinks by under 2x, bilinearly (1 when it shrinks by
    less than 2x). The shorter side (at least 3/4 of the longer) may then be enlarged, by at most 4/3: a
    slight blur along it, where shrinking by the shorter side would alias along the longer."""
    k = 1
    while k < 8 and max(box[2], box[3]) >= 2 * k * resolution:
        k *= 2
    return k


def on_level(box: tuple[int, int, int, int], k: int, h: int, w: int) -> tuple[int, int, int, int]:
    """A box (x0, y0, cw, ch) moved onto multiples of k (by under k pixels) inside an h x w frame: a crop that is
    then cut exactly from a 1/k level (Pyramid.view), with no sub-pixel shift against its depth cells."""
    if k == 1:
        return box
    x0, y0, cw, ch = box
    wk, hk = w // k * k, h // k * k
    cw, ch = max(k, min(wk, k * round(cw / k))), max(k, min(hk, k * round(ch / k)))
    return min(k * round(x0 / k), wk - cw), min(k * round(y0 / k), hk - ch), cw, ch


class Pyramid:
    """One frame's colour at 1/k scales, k a power of two: the level it was decoded at (a JPEG's scaled decode)
    and, on demand, area halvings of it. A crop that shrinks 2x or more to its view is cut from the level that
    leaves it shrinking under 2x (its box on that level's grid: on_level) and resized bilinearly from there:
    close to the area average of the full-size crop (tests/dpr_data/loaders states how close) at a fraction of
    INTER_AREA's cost at non-integer factors."""

    def __init__(self, img: np.ndarray, k: int = 1, size: tuple[int, int] | None = None):
        self.levels = {k: img}
        self.size = size if size is not None else img.shape[:2]  # (H, W) of the full-size frame

    def level(self, k: int) -> tuple[int, np.ndarray]:
        """The finest level at or under 1/k: (its k, its image)."""
        have = max((j for j in self.levels if j <= k), default=None)
        if have is None:
            raise RuntimeError(f"no level at or under 1/{k} (have {sorted(self.levels)})")  # a caller's bug, not data
        while have < k:
            img = self.levels[have]
            hh, ww = img.shape[0] // 2, img.shape[1] // 2
            if min(hh, ww) == 0:
                break
            have *= 2
            self.levels[have] = cv2.resize(img[:2 * hh, :2 * ww], (ww, hh), interpolation=cv2.INTER_AREA)
        return have, self.levels[have]

    def crop(self, box: tuple[int, int, int, int], k: int = 1) -> np.ndarray:
        """The crop (x0, y0, cw, ch) in full-size pixels, cut from the 1/k level (the box on multiples of k, as
        draw_view puts it): a view into the level, not a copy."""
        x0, y0, cw, ch = box
        k, img = self.level(k)
        return img[y0 // k:(y0 + ch) // k, x0 // k:(x0 + cw) // k]

    def view(self, box: tuple[int, int, int, int], flip: bool, resolution: int, k: int = 1) -> np.ndarray:
        """The (resolution, resolution, 3) uint8 view of a crop (Pyramid.crop), resized bilinearly and flipped."""
        return resize_view(self.crop(box, k), flip, resolution)


def resize_view(crop: np.ndarray, flip: bool, resolution: int) -> np.ndarray:
    img8 = cv2.resize(crop, (resolution, resolution), interpolation=cv2.INTER_LINEAR)
    return cv2.flip(img8, 1) if flip else img8


def render_view(colour: Pyramid, pooled: tuple[np.ndarray, np.ndarray] | None, d: ViewDraw, resolution: int,
                on_device: bool = False, normalize: bool = True, stage=_untimed) -> dict[str, np.ndarray]:
    """A drawn view's pixels: crop, resize and flip from the colour pyramid, its pooled depth and validity
    ((F, F) each, from DepthPooler; None for colour only), and the photometric half (or, on_device, the uint8
    view and its parameters as `aug`). A crop of fewer pixels than its view (most at 224 px) is jittered and
    blurred before it is resized up (photometric_colour): the same steps on fewer pixels."""
    out = {"coords": d.coords}
    if pooled is not None:
        out.update(depth=pooled[0][None], depth_valid=pooled[1][None])
    with stage("crop, resize, flip"):
        crop = colour.crop(d.box, d.reduce)
    if on_device or crop.shape[0] * crop.shape[1] >= resolution * resolution:
        with stage("crop, resize, flip"):
            img8 = resize_view(crop, d.flip, resolution)
        with stage("colour jitter, blur, normalise"):
            if on_device:
                return {"view": planes(img8), **out, "aug": d.params}
            return {"view": photometric_u8(img8, d.params, normalize), **out}
    with stage("colour jitter, blur, normalise"):
        crop = photometric_colour(crop, d.params, resolution, crop.shape[1] / resolution, crop.shape[0] / resolution)
    with stage("crop, resize, flip"):
        img8 = resize_view(crop, d.flip, resolution)
    with stage("colour jitter, blur, normalise"):
        return {"view": _finish(img8, bool(d.params[8]), normalize), **out}


def augment_view(rgb: np.ndarray | Pyramid, depth: np.ndarray | DepthPooler | None, a: ViewAugment,
                 resolution: int, rng: np.random.Generator, scale=(0.08, 1.0), on_device: bool = False,
                 normalize: bool = True, geometry: list | None = None, stage=_untimed) -> dict[str, np.ndarray]:
    """One view of a frame: rgb (H, W, 3) uint8 (or its Pyramid) and its depth on the same grid (metres, or a
    DepthPooler): draw_view, then render_view.

    on_device: stop after the geometry (crop, resize, flip, depth pooling) and return the view as uint8
    with its drawn photometric parameters (`aug`), for PhotometricAugment to apply batched on the device.
    normalize=False: the augmented view stays uint8 (device.FinishViews normalises it). `geometry`: a list that
    receives (box, flip), for callers that map points into the view (the pair stream). `stage`: a Stages, to
    time the view's geometry, depth pooling and photometric half apart."""
    colour = rgb if isinstance(rgb, Pyramid) else Pyramid(rgb)
    pooler = None
    if depth is not None:  # else colour only (the pair stream, which matches cells through its own geometry)
        with stage("depth pooling"):
            pooler = depth if isinstance(depth, DepthPooler) else DepthPooler(np.ascontiguousarray(depth, np.float32))
    with stage("crop, resize, flip"):
        d = draw_view(*colour.size, a, resolution, rng, scale)
    if geometry is not None:
        geometry.append((d.box, d.flip))
    pooled = None
    if pooler is not None:
        with stage("depth pooling"):
            pooled = pooler.pool(d.box, d.flip, resolution)
    return render_view(colour, pooled, d, resolution, on_device, normalize, stage)


AUGMENT_MODES = ("loader", "device", "device-decode")


class PretrainTransform:
    """Decodes one build-scannet sample (jpg + depth.png or depth.npy.zst + json) into two views.

    Both views are drawn first (their boxes need only the frame's size), so the JPEG is decoded in the DCT domain
    at the coarsest scale both crops allow (1/2, 1/4 or 1/8 where both shrink that much to their views), and a crop
    that shrinks further than the other is cut from an area halving of it (Pyramid). Views come out uint8; with
    normalize=True its `collate` (the loader's) makes them float32 and ImageNet-normalised as it stacks them."""

    def __init__(self, resolution: int, scale=(0.08, 1.0), augment: str = "loader", normalize: bool = True,
                 stages: Stages | None = None, color: str = "twist"):
        if augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {', '.join(AUGMENT_MODES)}, got {augment!r}")
        if color not in COLOR_MODES:
            raise ValueError(f"color must be one of {', '.join(COLOR_MODES)}, got {color!r}")
        self.resolution, self.scale, self.augment, self.color = resolution, scale, augment, color
        self.on_device, self.normalize = augment == "device", normalize
        self.views = tuple(replace(v, color=color) for v in (VIEW1, VIEW2))
        self.stage = stages if stages is not None else _untimed
        self.batches = BatchBuffers()  # the batches' arrays, reused once the caller lets go of them

    def collate(self, samples: list[dict]) -> dict:
        """The loader's collate for this transform: views ImageNet-normalised to float32 as the batch is stacked
        (normalize=True, augment="loader"), else stacked as they are; into arrays reused once the caller has let
        go of the batch they made (stream.BatchBuffers)."""
        return collate(samples, self.normalize and self.augment == "loader", self.batches)

    def _encoded(self, key: str, jpeg: bytes, raw: np.ndarray, unit: float, draws: list[ViewDraw]) -> dict:
        """augment="device-decode": the JPEG stays encoded; boxes, flips and parameters were drawn as in the other
        modes, so one seed gives the same views in every mode."""
        if not (jpeg[:2] == b"\xff\xd8" and jpeg.rstrip(b"\x00")[-2:] == b"\xff\xd9"):
            raise DecodeError("undecodable jpg (no JPEG start/end markers)")  # skipped and counted here, not on the GPU
        out = {"key": key, "jpeg": np.frombuffer(jpeg, np.uint8), "depth_raw": raw,
               "depth_unit": np.float32(unit)}
        for i, d in enumerate(draws, 1):
            out.update({f"box{i}": np.array(d.box, np.int64), f"flip{i}": np.bool_(d.flip), f"coords{i}": d.coords,
                        f"aug{i}": d.params})
        return out

    def __call__(self, key: str, members: dict[str, bytes], rng: np.random.Generator) -> dict:
        depth_ext = frame_members(members)
        stage, r = self.stage, self.resolution
        with stage("depth decode"):
            raw = decode_member(depth_ext, members[depth_ext])  # uint16 until here
        with stage("json"):
            unit = float(decode_member("json", members["json"]).get("depth_unit", 0.001))
        with stage("crop, resize, flip"):
            draws = [draw_view(*raw.shape, a, r, rng, self.scale) for a in self.views]
        if self.augment == "device-decode":
            return self._encoded(key, members["jpg"], raw, unit, draws)
        with stage("jpeg decode"):
            k = min(d.reduce for d in draws)
            colour = Pyramid(decode_jpeg(members["jpg"], k, size=raw.shape), k, raw.shape)
        with stage("depth pooling"):
            depth = DepthPooler(raw, unit)
            pooled, valid = depth.pool_views([d.box for d in draws], [d.flip for d in draws], r)
        # uint8 views: `collate` normalises them (normalize=True) straight into the batch
        v1, v2 = (render_view(colour, (pooled[i], valid[i]), d, r, self.on_device, False, stage)
                  for i, d in enumerate(draws))
        return {"key": key, "depth_range": depth.depth_range, **{f"{k}1": v for k, v in v1.items()},
                **{f"{k}2": v for k, v in v2.items()}}


_EVERY_ARRAY_NEW = BatchBuffers(keep=0)


def collate(samples: list[dict], normalize: bool = False, buffers: BatchBuffers | None = None) -> dict:
    """Stack a batch. normalize: the uint8 views become float32, ImageNet-normalised, written once into the batch
    (a lookup table per colour plane) rather than made per sample and copied again: at 224 px the float32 views are
    1.2 MB a sample, and memory traffic, not arithmetic, is what normalising costs. `buffers`: the batch's arrays
    come from (and return to) this pool."""
    views = ("view1", "view2") if normalize else ()
    pool = buffers if buffers is not None else _EVERY_ARRAY_NEW
    out = {k: torch.from_numpy(pool.stack([s[k] for s in samples])) for k in samples[0]
           if k not in ("key", "jpeg", *views)}
    for k in views:
        x = pool.empty((len(samples), *samples[0][k].shape), np.float32)
        for i, s in enumerate(samples):
            for ch in range(x.shape[1]):
                cv2.LUT(s[k][ch], _NORMALISED[ch], dst=x[i, ch])
        out[k] = torch.from_numpy(x)
    out["key"] = [s["key"] for s in samples]
    if "jpeg" in samples[0]:  # encoded frames of different lengths: a list, as torchvision.io.decode_jpeg takes
        out["jpeg"] = [torch.from_numpy(s["jpeg"].copy()) for s in samples]
    return out


def pretrain_loader(path: str | os.PathLike, split: str = "train", *, batch_size: int, resolution: int = 224,
                    seed: int = 0, num_workers: int = 0, scale=(0.08, 1.0), augment: str = "loader",
                    normalize: bool = True, color: str = "twist", **kwargs) -> ShardLoader:
    """A resumable, DDP-aware loader of two-view batches (see the module doc). `loader.transform.resolution`
    can be changed between epochs (the paper: 112 px for 90% of the epochs, then 224).

    color: the colour jitter, "twist" (one colour matrix per view, as DALI's ColorTwist: the default) or "hsv"
    (torchvision's brightness, contrast, saturation and HSV hue steps, each clamped; about 4x its cost).
    augment="device": the loader does the geometry only and yields uint8 views plus `aug1`/`aug2` (B, 10)
    photometric parameters (AUG_FIELDS); `PhotometricAugment()(batch)` finishes them batched on the training device
    (about 4x less CPU per sample; see the README's loader benchmark).
    augment="device-decode": the loader decodes only the depth PNG and draws the views' boxes, flips and
    parameters; `DeviceViews(resolution)(batch, device)` (device.py) decodes the JPEGs there (nvjpeg on CUDA),
    crops, flips, pools depth and runs PhotometricAugment: the same views as augment="device" up to
    resampling (tested).
    normalize=False (augment="loader"): the fully augmented views come as uint8, a quarter of the bytes to
    collate, pin and send; `device.FinishViews` (which finishes any mode) normalises them on the device."""
    transform = PretrainTransform(resolution, scale, augment, normalize, color=color)
    return ShardLoader(path, split, transform, transform.collate,
                       batch_size=batch_size, seed=seed, num_workers=num_workers, kind="scannet", **kwargs)
