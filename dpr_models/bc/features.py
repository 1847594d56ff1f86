"""A frozen encoder's features, computed once per (demos split, encoder, image transform) and reused.

A frozen probe of an encoder (the protocol of R3M and CortexBench) trains only the policy after the encoder, so
the encoder's output on each sample never changes: it is computed once, here, and the BC stream then batches it
in place of the images (`bc_loader(features=...)`, a dpr_data FeatureTable read in place of the shards: the same
samples in the same order), so training runs at the head's speed. Features are float32, computed on the run's device
without autocast (an uncached run under --bf16 computes them in bf16: the two agree to bf16's precision).

    CACHE/<key>.safetensors   features (N, 512, h, w), proprio (N, D), goal (N, g), action (N, a) float32 in the
                              split's stored order (the shards' state, not normalised), with metadata: keys (the N
                              sample keys, JSON) and identity (what the key hashes, JSON)

The key is the SHA-256 of the identity: the split's shards (their SHA-256 from the manifest), the encoder's
weights (every tensor of its state, BN statistics included) and the image transform (cameras and their order,
size, depth, normalisation). Change any of them and the key changes, so a new cache is built; an older one is
never read for them. A file is written under a temporary name and renamed into place: a killed build leaves no
cache, only a temporary that the next build replaces.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from dpr_data.loaders import DataError, FeatureTable, ShardRoot, bc_loader

log = logging.getLogger(__name__)
FORMAT = "dpr-bc-features/1"
ARRAYS = ("features", "proprio", "goal", "action")  # the tensors of a cache file


def default_cache_dir() -> Path:
    """$DPR_FEATURE_CACHE, else ~/.cache/dpr/features."""
    return Path(os.environ.get("DPR_FEATURE_CACHE") or Path.home() / ".cache" / "dpr" / "features")


def tensors_digest(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of a state dict's names, dtypes, shapes and values."""
    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k].detach().cpu().contiguous()
        h.update(f"{k}|{v.dtype}|{tuple(v.shape)}|".encode())
        h.update(v.reshape(-1).view(torch.uint8).numpy().tobytes() if v.numel() else b"")
    return h.hexdigest()


def split_exists(demos: str | os.PathLike, split: str) -> bool:
    record = ShardRoot(demos).manifest().splits.get(split)
    return bool(record and record.shards and record.num_samples)


def identity(demos: str | os.PathLike, split: str, encoder: torch.nn.Module, image_identity: dict) -> dict:
    root = ShardRoot(demos)
    record = root.manifest().splits.get(split)
    if record is None or not record.shards:
        raise DataError(f"{root}: no shards for split {split!r}")
    return {"format": FORMAT, "split": split, "samples": record.num_samples,
            "shards": [s.sha256 for s in record.shards], "encoder": tensors_digest(encoder.state_dict()),
            "image": image_identity}


def cache_path(cache_dir: Path, ident: dict) -> Path:
    key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()
    return Path(cache_dir) / f"{key[:32]}.safetensors"


def read_table(path: Path, ident: dict, shards: list[tuple[str, int]]) -> FeatureTable:
    """A cache file, checked against the identity its name stands for (one-line DataError otherwise)."""
    fix = "delete it and rerun to rebuild it"
    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
            saved = json.loads(meta.get("identity", "null"))
            keys = json.loads(meta["keys"])
            arrays = {k: f.get_tensor(k) for k in ARRAYS}
    except (SafetensorError, OSError, KeyError, ValueError) as e:
        raise DataError(f"{path}: not a readable feature cache, truncated or damaged ({type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}; {fix})") from None
    if saved != ident:
        raise DataError(f"{path}: a feature cache of another dataset, encoder or image transform than its name says "
                        f"({fix})")
    try:
        return FeatureTable(keys, **arrays, shards=shards, where=str(path))
    except DataError as e:
        raise DataError(f"{e} ({fix})") from None


@torch.no_grad()
def build_table(demos: str | os.PathLike, split: str, encoder: torch.nn.Module, depth: bool, device: torch.device,
                batch_size: int = 64, progress: bool = True) -> FeatureTable:
    """Run the encoder (eval mode) over every sample of the split, in stored order, on the images the trainer's
    un-augmented stream gives (batches of one sample: none is dropped), and keep each step's state beside."""
    loader = bc_loader(demos, split, batch_size=1, depth=depth, normalize=False, shuffle=False, rank=0, world_size=1,
                       on_error="raise")
    was_training = encoder.training
    encoder.eval()
    n = loader.samples_per_epoch
    keys, images, features = [], [], None  # features: (N, ...) allocated at the first batch's shape
    state = {"proprio": [], "goal": [], "action": []}
    bar = tqdm(total=n, unit="sample", desc=f"features {split}", disable=not progress, dynamic_ncols=True)

    def flush():
        nonlocal features
        z = encoder(torch.cat(images).to(device)).float().cpu()
        if features is None:
            features = torch.empty((n, *z.shape[1:]), dtype=torch.float32)
        done = len(keys) - len(images)
        features[done:done + len(z)] = z
        bar.update(len(images))
        images.clear()

    for b in loader:
        keys.extend(b["key"])
        images.append(b["images"])
        state["proprio"].append(torch.cat(list(b["proprio"].values()), dim=1))  # the groups tile the flat vector
        state["goal"].append(b["goal"])
        state["action"].append(b["action"])
        if len(images) == batch_size:
            flush()
    if images:
        flush()
    bar.close()
    encoder.train(was_training)
    arrays = {"features": features, **{k: torch.cat(v).float() for k, v in state.items()}}
    return FeatureTable(keys, **{k: v.numpy() for k, v in arrays.items()}, shards=loader.shards)


def cached_features(demos: str | os.PathLike, split: str, encoder: torch.nn.Module, image_identity: dict,
                    depth: bool, device: torch.device, cache_dir: Path | None = None, progress: bool = True) -> FeatureTable:
    """The split's features under `encoder`: read from the cache when it holds them, else computed and stored."""
    ident = identity(demos, split, encoder, image_identity)
    shards = [(s.path, s.num_samples) for s in ShardRoot(demos).manifest().splits[split].shards]
    path = cache_path(Path(cache_dir) if cache_dir else default_cache_dir(), ident)
    if path.exists():
        table = read_table(path, ident, shards)
        log.info("features of %s/%s read from the cache %s", demos, split, path)
        return table
    table = build_table(demos, split, encoder, depth, device, progress=progress)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # a name of its own: two runs building the same cache at once each write theirs, the last rename wins
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            save_file({k: torch.from_numpy(np.ascontiguousarray(getattr(table, k))) for k in ARRAYS}, tmp,
                      metadata={"identity": json.dumps(ident, sort_keys=True), "keys": json.dumps(table.keys)})
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except (OSError, SafetensorError) as e:  # a full disk, a read-only cache folder
        raise DataError(f"{path}: the feature cache could not be written ({type(e).__name__}: {e})") from None
    log.info("features of %s/%s cached in %s", demos, split, path)
    return table
