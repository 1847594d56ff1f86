"""Per-sample arrays of one split held in memory, read by the BC stream in place of its shards.

A frozen encoder's output never changes, so `dpr_models.bc.features` computes it once per split and stores it with
each step's state (flat proprioception, goal, action, as the shards hold them). `bc_loader(features=table)` then
plans, shuffles and batches exactly as it does over the shards (the same samples in the same order for the same
seed, epoch and worker count) but reads `table` instead of the tar files: no shard is opened and no image
decoded, so an epoch costs what the policy after the encoder costs.

    table = FeatureTable(keys, features, proprio, goal, action, shards=[(path, num_samples), ...])
    table[key]          -> features (...) float32 of one sample
    table.state(key)    -> (flat proprio (D,), goal (g,), action (a,)) float32, not normalised
    table.read_span(root, span)  -> (key, {}) for samples [start, stop) of one shard: the stream's reader

Rows are in the split's stored order (its shards in manifest order, each shard's samples in order). The match with
the shard stream holds while BC's transform draws nothing from the stream's generator without images (it draws
only the random shift, which cached features never have): a transform that drew random numbers for the state would
shuffle the two streams apart.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from ..errors import DprDataError
from .plan import ShardSpan


class FeatureTable:
    def __init__(self, keys: list[str], features: np.ndarray, proprio: np.ndarray, goal: np.ndarray,
                 action: np.ndarray, shards: list[tuple[str, int]], where: str = "feature table"):
        n = len(keys)
        lengths = {"features": len(features), "proprio": len(proprio), "goal": len(goal), "action": len(action),
                   "shards": sum(c for _, c in shards)}
        bad = {k: v for k, v in lengths.items() if v != n}
        if bad:
            raise DprDataError(f"{where}: {n} keys, but " + ", ".join(f"{v} {k}" for k, v in bad.items()))
        self.keys, self.features, self.proprio, self.goal, self.action = keys, features, proprio, goal, action
        self.where = where
        self.index = {k: i for i, k in enumerate(keys)}
        if len(self.index) != n:
            raise DprDataError(f"{where}: a sample key appears twice")
        self.spans, start = {}, 0
        for path, count in shards:
            self.spans[path] = (start, start + count)
            start += count

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.features[self.index[key]]

    def state(self, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = self.index[key]
        return self.proprio[i], self.goal[i], self.action[i]

    def read_span(self, root, span: ShardSpan) -> Iterator[tuple[str, dict[str, bytes]]]:
        if span.path not in self.spans:
            raise DprDataError(f"{self.where}: holds no shard {span.path} of {root}")
        first, _ = self.spans[span.path]
        for i in range(first + span.start, first + span.stop):
            yield self.keys[i], {}
