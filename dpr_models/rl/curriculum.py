"""Where demo-started training episodes begin (`--demo-resets`): anywhere along the demos (uniform), or RFCL's
reverse curriculum (Tao et al. 2024), kept per demo in the training process and handed to the env processes.

Reverse: each demo's start begins at its last step (one action from success). Once the episodes started at a
demo's current start succeed in at least `threshold` of the last `window` of them, that start moves `step` steps
back, until it reaches the demo's first step (its task's own initial state, from the demo's seed). A policy
thus learns a long task backwards from where the demos end: StackCube's release before its placing, placing
before carrying.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ReverseCurriculum:
    def __init__(self, lengths: np.ndarray, step: int, threshold: float, window: int):
        self.lengths = np.asarray(lengths, np.int64)
        self.step, self.threshold, self.window = int(step), float(threshold), int(window)
        self.pointers = self.lengths - 1  # the step each demo's episodes start from
        self.recent = [deque(maxlen=self.window) for _ in self.lengths]

    def record(self, demo: int, step: int, success: bool) -> None:
        """An episode started from `demo` at `step` ended; only starts at the demo's current pointer count."""
        if 0 <= demo < len(self.lengths) and step == self.pointers[demo]:
            self.recent[demo].append(bool(success))

    def advance(self) -> bool:
        """Move back every demo whose current start is mastered; True if any moved."""
        moved = False
        for j, r in enumerate(self.recent):
            if self.pointers[j] > 0 and len(r) == self.window and sum(r) >= self.threshold * self.window:
                self.pointers[j] = max(0, self.pointers[j] - self.step)
                r.clear()
                moved = True
        return moved

    def remaining(self) -> float:
        """Mean share of each demo still ahead of its start (1: every start at the last step; 0: at the first)."""
        return float(np.mean(self.pointers / np.maximum(1, self.lengths - 1)))

    def state_dict(self) -> dict:
        return {"pointers": self.pointers.tolist(), "recent": [list(r) for r in self.recent]}

    def load_state_dict(self, d: dict) -> None:
        p = np.asarray(d["pointers"], np.int64)
        if len(p) != len(self.lengths) or not ((0 <= p) & (p < self.lengths)).all():
            raise ValueError(f"the saved curriculum's starts ({len(p)} demos) do not fit the run's {len(self.lengths)} "
                             "replayed demos")
        self.pointers = p
        self.recent = [deque(r, maxlen=self.window) for r in d["recent"]]
