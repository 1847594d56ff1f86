"""A demonstration as typed arrays, and its samples: one per step, key `<trajectory:06d>/<step:04d>`.

Members: `<cam>.png` (lossless RGB) for each camera, `<cam>.depth.png` (uint16 mm; `<cam>.depth.npy.zst` with
--depth-codec zstd: shards/depth_codec.py) when depth was asked for, `proprio.npy` (float32, flat: see the manifest's proprio_groups), `action.npy`, `goal.npy` (float32),
`json` (task, trajectory, step, seed, reward, success, done); `executed_action.npy` where the build stepped noisy
actions (collect-demos --action-noise: `action.npy` is then the expert's own action, this one what the env ran).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from typing import Iterator

import cv2
import numpy as np

from ..errors import SourceError
from ..shards.depth_codec import PNG_COMPRESSION, encode_depth  # PNG_COMPRESSION: the builders' one zlib level
from .observations import flatten, group_slices


def check_finite(values: np.ndarray, what: str, where: str) -> None:
    """One SourceError line naming `what` and the first step (row) holding a NaN or infinity."""
    ok = np.isfinite(values)
    if not ok.all():
        step, *col = np.argwhere(~ok)[0]
        raise SourceError(f"{where}: {what} at step {int(step)} is not finite "
                          f"({values[(step, *col)]!r}{f' in component {int(col[0])}' if col else ''})")


def check_finite_actions(actions: np.ndarray, where: str) -> None:
    check_finite(actions, "action", where)


@dataclass
class Trajectory:
    """T steps. Observation arrays hold the observation *before* each step's action."""

    task: str
    seed: int | None
    images: dict[str, np.ndarray]  # cam -> (T, H, W, 3) uint8 RGB
    proprio: dict[str, np.ndarray]  # group -> (T, d) float32
    goal: np.ndarray  # (T, g) float32
    actions: np.ndarray  # (T, a) float32
    rewards: np.ndarray  # (T,) float32, NaN where not recorded
    success: np.ndarray  # (T,) bool, after each step
    done: np.ndarray  # (T,) bool
    source: str = ""
    depths: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> (T, H, W) uint16 mm
    executed_actions: np.ndarray | None = None  # (T, a) what the env stepped, where noise was added to `actions`

    def __post_init__(self) -> None:
        T = len(self.actions)
        where = self.source or self.task
        if T == 0:
            raise SourceError(f"{where}: trajectory has no steps")
        arrays = {"goal": self.goal, "rewards": self.rewards, "success": self.success, "done": self.done,
                  **{f"image {k}": v for k, v in self.images.items()}, **{f"proprio {k}": v for k, v in self.proprio.items()},
                  **{f"depth {k}": v for k, v in self.depths.items()}}
        for name, a in arrays.items():
            if len(a) != T:
                raise SourceError(f"{where}: {name} has {len(a)} steps, actions have {T}")
        # every float array written (proprio, goal, actions): a NaN would pass into stats.json and train to NaN
        check_finite_actions(self.actions, where)
        check_finite(self.goal, "goal", where)
        for k, v in self.proprio.items():
            check_finite(v, f"proprio {k}", where)
        if self.executed_actions is not None:
            if self.executed_actions.shape != self.actions.shape:
                raise SourceError(f"{where}: executed actions are {self.executed_actions.shape}, actions {self.actions.shape}")
            check_finite(self.executed_actions, "executed action", where)

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def succeeded(self) -> bool:
        return bool(self.success[-1])

    @property
    def proprio_groups(self) -> list[dict]:
        return group_slices(self.proprio)

    def samples(self, trajectory_id: int, depth_codec: str = "png") -> Iterator[tuple[str, dict[str, bytes]]]:
        flat = flatten(self.proprio)
        for t in range(self.length):
            members: dict[str, bytes] = {}
            for cam, imgs in self.images.items():
                members[f"{cam}.png"] = _png(imgs[t][..., ::-1])
                if cam in self.depths:
                    ext, data = encode_depth(np.ascontiguousarray(self.depths[cam][t], np.uint16), depth_codec)
                    members[f"{cam}.{ext}"] = data
            members["proprio.npy"] = _npy(flat[t])
            members["action.npy"] = _npy(self.actions[t])
            if self.executed_actions is not None:
                members["executed_action.npy"] = _npy(self.executed_actions[t])
            members["goal.npy"] = _npy(self.goal[t])
            reward = float(self.rewards[t])
            members["json"] = json.dumps({
                "task": self.task, "trajectory": trajectory_id, "step": t, "seed": self.seed,
                "reward": reward if np.isfinite(reward) else None,
                "success": bool(self.success[t]), "done": bool(self.done[t]),
            }, sort_keys=True, separators=(",", ":")).encode()
            yield f"{trajectory_id:06d}/{t:04d}", members


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    assert ok
    return buf.tobytes()


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()
