"""Our shards as a Ray Data dataset: `ray.data.read_webdataset` over a split's shards, decoded by our decoders.

    ds = ray_dataset("/data/scannet", "train")           # or s3://bucket/scannet
    ds.count()                                            # the manifest's samples of the split
    row = ds.take(1)[0]   # {"__key__": "scene0000_00/000000", "jpg": (H, W, 3) uint8 RGB, "depth.png": (H, W) uint16 mm,
                          #  "json": {...}, ...}; demos: "<group>.npy" arrays, "actions.npy", ...

Why a helper rather than read_webdataset's own decoder: ours is the one the loaders use (shards/decode.py), so a
row holds exactly the arrays our loaders decode (the same JPEG decoder, bit for bit; 16-bit depth kept), and a
member of an extension we do not write is refused, never unpickled (webdataset's default handlers unpickle
`.pyd` members). Ray Data's own decoder reads our shards too (plain `read_webdataset(dir)`: depth stays uint16,
RGB through PIL), which the README's recipe shows.
"""

from __future__ import annotations

import os

from ..errors import DprDataError
from ..shards.decode import decode_member
from .root import ShardRoot, check_complete


def decode_sample(sample: dict) -> dict:
    """A WebDataset sample (its `__key__`, `__url__` and member bytes by extension) -> its members decoded."""
    return {k: v if k.startswith("__") else decode_member(k, v) for k, v in sample.items()}


def split_urls(path: str | os.PathLike, split: str) -> list[str]:
    """The shards of `split` in manifest order (local paths or the URLs of an fsspec root)."""
    root = ShardRoot(path)
    manifest = root.manifest()
    check_complete(manifest, root)
    if split not in manifest.splits:
        raise ValueError(f"{root}: no split {split!r} (it has {', '.join(manifest.splits) or 'none'})")
    bad = root.damaged(manifest.splits[split].shards)  # Ray would read a cut shard's first samples as all it has
    if bad:
        raise DprDataError(bad[0][1])
    return [root.where(s.path) for s in manifest.splits[split].shards]


def ray_dataset(path: str | os.PathLike, split: str = "train", **read_args):
    """A split of a dpr build as a `ray.data.Dataset`, one row per sample (see the module doc). `read_args` go
    to `ray.data.read_webdataset` (e.g. `override_num_blocks`, `filesystem`)."""
    try:
        import ray.data
    except ImportError:
        raise ImportError("ray_dataset needs Ray Data: pip install 'dpr[ray]'") from None
    return ray.data.read_webdataset(split_urls(path, split), decoder=decode_sample, **read_args)
