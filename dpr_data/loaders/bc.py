"""The behaviour-cloning stream over collect-demos / convert-demos shards.

Per batch of B steps:
  images   (B, 3, 2H, W) float32, ImageNet-normalised: the two camera views (manifest order, base first)
           stacked along the height, as the paper's encoder sees them (two 128x128 views -> 256x128)
  proprio  {group: (B, d)} float32, split by the manifest's proprio_groups
  goal     (B, g) float32
  action   (B, a) float32
  key      list of sample keys
With normalize=True, proprio groups, goal (as goal_pos) and action are standardised with the train split's
stats.json ((x - mean) / std; a constant dimension keeps std 1); `loader.transform.unnormalize_action(a)`
inverts it for the policy's outputs. With depth=True (demos recorded with --depth) images get a fourth
channel: each view's depth in metres over DEPTH_RANGE_M, clipped to [0, 1], then (x - 0.5) / 0.25, stacked
like the RGB (the RGBD-fusion baseline's input). With shift=P (the train split's augmentation) each view is
padded by P pixels (its border repeated) and cropped back at a random offset, independently per view and per
sample, its depth with it: DrQ's random shift (4 px at 84 px there). With features=T (a FeatureTable: a frozen
encoder's cached output and each step's state, see features.py) a batch carries `features` (B, ...) float32 in
place of `images`, and the stream reads T instead of the shards (the same samples in the same order). `loader.transform.spec()` gives the shapes a
policy needs. The same transform, without the shift, turns live simulator observations into the same tensors
(see online.py).
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import torch

from ..errors import DprDataError
from ..shards.decode import DecodeError, decode_member
from ..shards.depth_codec import DEPTH_MEMBERS
from ..shards.manifest import STATE_ONLY, state_only
from .features import FeatureTable
from .pretrain import MEAN, STD, planes
from .root import ShardRoot
from .stream import ShardLoader

STATS_NAME = "stats.json"
DEPTH_RANGE_M = 2.0  # tabletop scenes: the cameras see nothing useful beyond 2 m


def _ms(d: dict) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(d["mean"], np.float32)
    std = np.asarray(d["std"], np.float32)
    return mean, np.where(std > 1e-6, std, 1.0).astype(np.float32)


def check_has_images(manifest_extra: dict, root) -> None:
    """A BC policy reads the camera views: a state-only demos build (collect-demos --no-cameras) has none."""
    if state_only(manifest_extra):
        raise DprDataError(f"{root}: {STATE_ONLY}: no camera images for a BC "
                           "policy (collect the demos with their cameras; state experts train on it with dpr-train rl)")


def random_shift(view: np.ndarray, pad: int, dy: int, dx: int) -> np.ndarray:
    """(H, W[, C]) -> the same shape: padded by `pad` (edge pixels repeated), cropped at offset (dy, dx) in
    [0, 2 * pad]; (pad, pad) gives the view back."""
    h, w = view.shape[:2]
    padded = np.pad(view, ((pad, pad), (pad, pad)) + ((0, 0),) * (view.ndim - 2), mode="edge")
    return padded[dy:dy + h, dx:dx + w]


class BCTransform:
    def __init__(self, manifest_extra: dict, stats: dict | None, depth: bool = False, shift: int = 0,
                 features: FeatureTable | None = None):
        self.cameras = list(manifest_extra["cameras"])
        self.groups = [(g["name"], g["start"], g["stop"]) for g in manifest_extra["proprio_groups"]]
        self.action_dim = int(manifest_extra["action_dim"])
        self.image_size = int(manifest_extra["image_size"]) if self.cameras else None  # None: a state-only build
        self.depth = depth
        if shift < 0 or (self.image_size and shift >= self.image_size):
            raise ValueError(f"shift must be in [0, {self.image_size}) pixels, got {shift}")
        self.shift = shift
        if features is not None and shift:
            raise ValueError("cached features see each image as it is: they cannot be shifted (shift=0)")
        self.features = features
        self.stats = stats
        if stats is not None:
            self.norm = {name: _ms(stats["proprio"][name]) for name, _, _ in self.groups}
            self.action_norm = _ms(stats["action"])

    def unnormalize_action(self, a):
        if self.stats is None:
            return a
        mean, std = self.action_norm
        if isinstance(a, torch.Tensor):
            return a * torch.from_numpy(std).to(a) + torch.from_numpy(mean).to(a)
        return a * std + mean

    def spec(self) -> dict:
        """What a policy is built from: {proprio: {group: dim}, goal_dim, action_dim, in_channels, image (H, W)}."""
        goal = [b - a for name, a, b in self.groups if name == "goal_pos"]
        return {"proprio": {name: b - a for name, a, b in self.groups}, "goal_dim": goal[0] if goal else 0,
                "action_dim": self.action_dim, "in_channels": 4 if self.depth else 3,
                "image": [self.image_size * len(self.cameras), self.image_size], "cameras": self.cameras}

    def image_identity(self) -> dict:
        """What decides the images a policy sees from a dataset's pixels (a feature cache's key): cameras and their
        order, size, depth, the normalisation."""
        return {"cameras": self.cameras, "image_size": self.image_size, "depth": self.depth,
                "mean": MEAN.reshape(-1).tolist(), "std": STD.reshape(-1).tolist(), "depth_range_m": DEPTH_RANGE_M,
                "layout": "views stacked along the height"}

    def encode(self, views: list[np.ndarray], flat_proprio: np.ndarray, goal: np.ndarray,
               depths: list[np.ndarray] | None = None) -> dict:
        """One step's arrays -> the policy's inputs: views (H, W, 3) uint8 in camera order, flat proprio (D,),
        goal (g,), depths (H, W) uint16 mm per view (with depth=True)."""
        if len({v.shape for v in views}) != 1:
            views = [cv2.resize(v, views[0].shape[1::-1]) for v in views]
        img = (np.concatenate(views, axis=0).astype(np.float32) / 255.0 - MEAN) / STD
        if self.depth:
            d = [cv2.resize(x, v.shape[1::-1], interpolation=cv2.INTER_NEAREST) for x, v in zip(depths, views)]
            d = np.clip(np.concatenate(d, axis=0).astype(np.float32) / (1000.0 * DEPTH_RANGE_M), 0.0, 1.0)
            img = np.concatenate([img, ((d - 0.5) / 0.25)[..., None]], axis=2)
        proprio, goal = self.normalized_state(flat_proprio, goal)
        return {"images": planes(img), "proprio": proprio, "goal": goal}

    def normalized_state(self, flat_proprio: np.ndarray, goal: np.ndarray) -> tuple[dict, np.ndarray]:
        """Flat proprio (D,) and goal (g,) -> ({group: (d,)}, (g,)) float32, standardised with the stats."""
        flat = np.asarray(flat_proprio, np.float32)
        proprio = {name: flat[a:b] for name, a, b in self.groups}
        goal = np.asarray(goal, np.float32)
        if self.stats is not None:
            proprio = {k: (v - self.norm[k][0]) / self.norm[k][1] for k, v in proprio.items()}
            if "goal_pos" in self.norm and goal.shape == self.norm["goal_pos"][0].shape:
                goal = (goal - self.norm["goal_pos"][0]) / self.norm["goal_pos"][1]
        return proprio, goal

    def __call__(self, key: str, members: dict[str, bytes], rng: np.random.Generator) -> dict:
        if self.features is not None:
            return self._from_table(key)
        for name in [f"{cam}.png" for cam in self.cameras]:
            if name not in members:
                raise DecodeError(f"missing member .{name}")
        views = [decode_member("png", members[f"{cam}.png"]) for cam in self.cameras]
        depths = None
        if self.depth:
            depths = []
            for cam in self.cameras:
                ext = next((f"{cam}.{d}" for d in DEPTH_MEMBERS if f"{cam}.{d}" in members), None)
                if ext is None:
                    raise DecodeError(f"missing member .{cam}.depth.png (collect the demos with --depth)")
                depths.append(decode_member(ext, members[ext]))
        if depths is not None:  # at each view's size first, so a shift moves both by the same pixels
            depths = [d if d.shape[:2] == v.shape[:2] else cv2.resize(d, v.shape[1::-1], interpolation=cv2.INTER_NEAREST)
                      for d, v in zip(depths, views)]
        if self.shift:
            offsets = rng.integers(0, 2 * self.shift + 1, size=(len(views), 2))
            views = [random_shift(v, self.shift, *o) for v, o in zip(views, offsets)]
            if depths is not None:
                depths = [random_shift(d, self.shift, *o) for d, o in zip(depths, offsets)]
        out = self.encode(views, decode_member("npy", members["proprio.npy"]),
                          decode_member("npy", members["goal.npy"]), depths)
        return {"key": key, **out, "action": self._action(members)}

    def _action(self, members: dict[str, bytes]) -> np.ndarray:
        return self._normalized_action(decode_member("npy", members["action.npy"]))

    def _normalized_action(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, np.float32)
        if self.stats is not None:
            action = (action - self.action_norm[0]) / self.action_norm[1]
        return action

    def _from_table(self, key: str) -> dict:
        try:
            features, flat, goal, action = self.features[key], *self.features.state(key)
        except KeyError:
            raise DecodeError(f"sample {key} is not in the feature table") from None
        proprio, goal = self.normalized_state(flat, goal)
        return {"key": key, "features": features, "proprio": proprio, "goal": goal,
                "action": self._normalized_action(action)}


def collate(samples: list[dict]) -> dict:
    pixels = "features" if "features" in samples[0] else "images"
    return {
        "key": [s["key"] for s in samples],
        pixels: torch.from_numpy(np.stack([s[pixels] for s in samples])),
        "proprio": {k: torch.from_numpy(np.stack([s["proprio"][k] for s in samples])) for k in samples[0]["proprio"]},
        "goal": torch.from_numpy(np.stack([s["goal"] for s in samples])),
        "action": torch.from_numpy(np.stack([s["action"] for s in samples])),
    }


def read_stats(root: str | os.PathLike | ShardRoot) -> dict:
    root = ShardRoot(root)
    try:
        stats = root.read_json(STATS_NAME)
    except FileNotFoundError:
        raise ValueError(f"{root / STATS_NAME}: missing (normalize=False reads without it)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{root / STATS_NAME}: not readable JSON: {e}") from None
    if not isinstance(stats, dict) or stats.get("action") is None:
        raise ValueError(f"{root / STATS_NAME}: no train statistics (empty train split)")
    return stats


def bc_loader(path: str | os.PathLike, split: str = "train", *, batch_size: int, seed: int = 0, num_workers: int = 0,
              normalize: bool = True, depth: bool = False, shift: int = 0,
              features: FeatureTable | None = None, **kwargs) -> ShardLoader:
    """A resumable, DDP-aware loader of BC batches from OUT/<task>, a local folder or an fsspec URL (see the
    module doc; shift: the random-shift augmentation's pad in pixels, 0 for none; features: a FeatureTable of the
    split, read in place of its shards and batched in place of the images)."""
    root = ShardRoot(path)
    loader = ShardLoader(root, split, None, collate, batch_size=batch_size, seed=seed, num_workers=num_workers,
                         kind="maniskill-demos", reader=features.read_span if features is not None else None, **kwargs)
    stats = read_stats(root) if normalize else None  # after the manifest: a wrong folder is named as such
    check_has_images(loader.manifest.model_extra, root)
    if depth and not loader.manifest.model_extra.get("depth"):
        raise ValueError(f"{root}: demos recorded without depth (collect or convert them with --depth)")
    loader.transform = BCTransform(loader.manifest.model_extra, stats, depth, shift, features)
    return loader
