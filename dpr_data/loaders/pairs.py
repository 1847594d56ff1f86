"""The frame-pair stream (Pri3D): two frames of one scene, one augmented view of each, and which feature cell of
view 2 shows what each cell of view 1 shows.

Pairs are planned from index.parquet alone (poses, each frame's mean depth) and one json per scene (its
intrinsics): a partner of frame a is a frame b of the same scene whose estimated overlap with a (frame a's pixels
at its mean depth that land inside frame b: geometry.frustum_overlap) lies in `overlap` (Pri3D: 30%-70%). No
frame is decoded to plan. Every frame with at least one partner is an anchor once per epoch; its partner is drawn
by (seed, epoch). The epoch's pairs (scenes shuffled, pairs shuffled within a scene) are laid end to end; each
rank takes an equal contiguous range and each DataLoader worker an equal contiguous part of it, and reads the
frames its pairs need scene by scene (each scene's frames are contiguous in its shard). Resumable like the other
loaders (state_dict: epoch, batches done).

Per batch (B pairs, resolution R, F = ceil(R / 32) cells a side, N = F * F):
  view1, view2      (B, 3, R, R) float32 ImageNet-normalised (uint8 with normalize=False): view 1 of frame a
                    (PixPro/BYOL view-1 augmentations), view 2 of frame b (view-2 augmentations)
  coords1, coords2  (B, 4) the crop boxes in each frame's normalised coordinates (x0 > x1 when flipped)
  cell_match        (B, N) int64: for cell i of view 1 (row-major), the cell of view 2 that shows the same surface
                    (from the exact pixel correspondences of the decoded depths, geometry.correspondences: of
                    the matches whose view-1 pixel lies in cell i's window, the one nearest its centre); -1: none
  overlap           (B,) float32: the share of frame a's pixels with a correspondence in frame b (exact)
  key1, key2        lists of the frames' keys
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import tarfile
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..errors import DprDataError
from ..geometry import correspondences
from ..shards.decode import DecodeError, decode_jpeg, decode_member, frame_members
from ..shards.manifest import SplitRecord
from .cells import ENCODER_STRIDE, feature_cells
from .plan import ShardSpan
from .pretrain import COLOR_MODES, VIEW1, VIEW2, augment_view
from .root import ShardRoot, check_complete, check_kind
from .stream import MAKE_UP_PASSES, STREAM_VERSION, dist_info, iter_span, one_thread_workers, resume_position

log = logging.getLogger(__name__)
MATCH_STRIDE = 4  # correspondences from every 4th pixel of frame a in x and y: ~19K points of a 640x480 frame
DECODED_BYTES = 256 << 20  # decoded frames a worker keeps for one scene's pairs (1.5 MB each at 640x480: ~170)


@dataclass(frozen=True)
class Frame:
    key: str
    shard: str
    position: int  # within its shard
    scene: str


@dataclass
class PairPlan:
    frames: list[Frame]
    partners: dict[int, np.ndarray]  # anchor frame -> candidate partner frames (indices into frames)
    skipped: dict[str, str]  # scene -> why it gives no pair


def _index_rows(root: ShardRoot, split: str) -> list[dict]:
    from ..shards.index import read_index

    table = read_index(root.url)
    missing = [c for c in ("key", "split", "shard", "scene", "camera_to_world", "depth_mean_m") if c not in table.column_names]
    if missing:
        raise DprDataError(f"{root / 'index.parquet'}: has no {', '.join(missing)} column (frame pairs need each "
                           "frame's pose and depth; rebuild with dpr-data build-scannet)")
    return table.to_pylist()


def _intrinsics(root: ShardRoot, frame: Frame) -> tuple[np.ndarray, tuple[int, int]]:
    try:
        for _, members in iter_span(root, ShardSpan(frame.shard, frame.position, frame.position + 1)):
            meta = decode_member("json", members["json"])
            return np.asarray(meta["intrinsics"], np.float64), (int(meta["width"]), int(meta["height"]))
    except (tarfile.TarError, OSError, EOFError, ValueError, KeyError, TypeError, DecodeError) as e:
        raise DprDataError(f"{root / frame.shard}: sample {frame.key} unreadable ({type(e).__name__}: {e}); run "
                           f"`dpr-data verify` on the build") from None
    raise DprDataError(f"{root / frame.shard}: sample {frame.key} not found at position {frame.position}")


def _overlaps(K: np.ndarray, size: tuple[int, int], poses: np.ndarray, depths: np.ndarray, grid: int = 8,
              block: int = 32) -> np.ndarray:
    """(n, n) estimated overlap of frame a (rows) with frame b (columns): geometry.frustum_overlap on a coarser
    grid x grid lattice, batched (`block` rows at a time: memory stays O(block * n), not O(n^2))."""
    w, h = size
    xs, ys = np.meshgrid((np.arange(grid) + 0.5) * w / grid - 0.5, (np.arange(grid) + 0.5) * h / grid - 0.5)
    rays = np.stack([(xs.ravel() - K[0, 2]) / K[0, 0], (ys.ravel() - K[1, 2]) / K[1, 1], np.ones(xs.size)], 1)
    pts = (rays[None] * depths[:, None, None]) @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]  # (n, g, 3)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    shift = np.einsum("bk,bkj->bj", t, R)[None, :, None, :]
    out = np.zeros((len(poses), len(poses)))
    for a0 in range(0, len(poses), block):
        cam = np.einsum("agk,bkj->abgj", pts[a0:a0 + block], R) - shift  # (block, b, g, 3)
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = K[0, 0] * cam[..., 0] / z + K[0, 2], K[1, 1] * cam[..., 1] / z + K[1, 2]
            ok = (z > 1e-6) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        out[a0:a0 + block] = ok.mean(-1)
    return out


def plan_pairs(root: ShardRoot, split: str, overlap: tuple[float, float] = (0.3, 0.7),
               left_out: frozenset[str] = frozenset()) -> PairPlan:
    """Candidate partners of every frame of the split (see the module doc), from the index and one json per scene;
    the frames of the shards in `left_out` (damaged: see ShardRoot.damaged) are in no pair."""
    listed = {s.path for s in root.manifest().splits.get(split, SplitRecord()).shards}
    rows = [r for r in _index_rows(root, split) if r["split"] == split]
    for r in rows:  # the index may only point at the split's own shards (never outside the build)
        if r["shard"] not in listed:
            raise DprDataError(f"{root / 'index.parquet'}: frame {r['key']} names shard {r['shard']!r}, which is not "
                               f"one of split {split!r}'s shards in the manifest (rebuild the index: dpr-data build-scannet)")
    rows = [r for r in rows if r["shard"] not in left_out]
    positions: dict[str, int] = {}
    frames, by_scene = [], {}
    for r in rows:
        pos = positions.get(r["shard"], 0)
        positions[r["shard"]] = pos + 1
        by_scene.setdefault(r["scene"], []).append(len(frames))
        frames.append(Frame(r["key"], r["shard"], pos, r["scene"]))
    # positions count rows of this split only; shards hold one split each, so they are positions in the shard
    partners: dict[int, np.ndarray] = {}
    skipped: dict[str, str] = {}
    lo, hi = overlap
    for scene, idx in by_scene.items():
        if len(idx) < 2:
            skipped[scene] = "a single frame"
            continue
        poses = np.array([rows[i]["camera_to_world"] for i in idx], np.float64).reshape(-1, 4, 4)
        depths = np.array([rows[i]["depth_mean_m"] or 0.0 for i in idx], np.float64)
        K, size = _intrinsics(root, frames[idx[0]])
        est = _overlaps(K, size, poses, depths)
        np.fill_diagonal(est, 0.0)
        ok = (est >= lo) & (est <= hi) & (depths[:, None] > 0)
        found = 0
        for a in range(len(idx)):
            cand = np.nonzero(ok[a])[0]
            if len(cand):
                partners[idx[a]] = np.array([idx[c] for c in cand], np.int64)
                found += 1
        if not found:
            skipped[scene] = f"no two of its {len(idx)} frames overlap by {lo:.0%}-{hi:.0%}"
    if not partners:
        why = "; ".join(f"{s}: {r}" for s, r in list(skipped.items())[:3])
        raise DprDataError(f"{root}: split {split} has no frame pair overlapping by {lo:.0%}-{hi:.0%} ({why})")
    for scene, why in skipped.items():
        log.warning("%s: scene %s gives no frame pair (%s): left out", root, scene, why)
    return PairPlan(frames, partners, skipped)


def epoch_pairs(plan: PairPlan, seed: int, epoch: int) -> list[tuple[int, int]]:
    """Every anchor once with a partner drawn by (seed, epoch); scenes shuffled, pairs shuffled within each."""
    rng = np.random.default_rng([seed, epoch, 7])
    scenes: dict[str, list[tuple[int, int]]] = {}
    for a, cand in plan.partners.items():
        scenes.setdefault(plan.frames[a].scene, []).append((a, int(cand[rng.integers(len(cand))])))
    order = sorted(scenes)
    out: list[tuple[int, int]] = []
    for s in (order[i] for i in rng.permutation(len(order))):
        pairs = scenes[s]
        out += [pairs[i] for i in rng.permutation(len(pairs))]
    return out


def match_cells(p1: np.ndarray, p2: np.ndarray, geo1, geo2, resolution: int) -> np.ndarray:
    """Pixel matches (frame a, frame b) and each view's (box, flip) -> (N,) view-2 cell for each view-1 cell, -1
    where none. A point belongs to the cell with the nearest centre (the windows of cells.py, with the strip past
    the last window given to the last cell, which the encoder's border cells see too). For cell i, of the
    matches in it (inside both views), the one nearest its centre gives its view-2 cell. Matches are one-to-one:
    where several view-1 cells land on one view-2 cell only the one whose match lies nearest its own centre keeps
    it (a repeated key would be a positive and a negative of the same logit in PointInfoNCE)."""
    f = feature_cells(resolution)
    out = np.full(f * f, -1, np.int64)

    def to_view(p: np.ndarray, geo) -> np.ndarray:
        (x0, y0, cw, ch), flip = geo
        u = (p[:, 0] + 0.5 - x0) / cw * resolution  # continuous view coordinates (pixel k spans [k, k + 1))
        v = (p[:, 1] + 0.5 - y0) / ch * resolution
        return np.stack([resolution - u if flip else u, v], 1)

    v1, v2 = to_view(p1, geo1), to_view(p2, geo2)
    inside = ((v1 >= 0) & (v1 < resolution)).all(1) & ((v2 >= 0) & (v2 < resolution)).all(1)
    v1, v2 = v1[inside], v2[inside]
    if not len(v1):
        return out
    s = ENCODER_STRIDE

    def cell(v: np.ndarray) -> np.ndarray:  # the cell whose window (stride wide around 32 i + 0.5) holds v
        ij = np.clip(np.floor((v - 0.5) / s + 0.5).astype(np.int64), 0, f - 1)
        return ij[:, 1] * f + ij[:, 0]

    c1, c2 = cell(v1), cell(v2)
    centre = (np.stack([c1 % f, c1 // f], 1) * s + 0.5).astype(np.float64)
    dist = np.hypot(*(v1 - centre).T)
    order = np.lexsort((dist, c1))  # by cell, nearest first
    first = np.ones(len(order), bool)
    first[1:] = c1[order][1:] != c1[order][:-1]
    pick = order[first]
    pick = pick[np.lexsort((dist[pick], c2[pick]))]  # by view-2 cell, the nearest first
    keep = np.ones(len(pick), bool)
    keep[1:] = c2[pick][1:] != c2[pick][:-1]
    pick = pick[keep]
    out[c1[pick]] = c2[pick]
    return out


class _Decoded:
    """The decoded frames of one scene's pairs: a frame is decoded once while it has pairs still to come (a frame is
    in two pairs on average: as an anchor and as a partner), dropped after its last, and at most DECODED_BYTES
    are kept (the least recently used goes first). Decoding is deterministic, so what is kept never changes a
    sample."""

    def __init__(self, pairs: list[tuple[int, int]]):
        self.uses: dict[int, int] = {}
        for p in pairs:
            for i in p:
                self.uses[i] = self.uses.get(i, 0) + 1
        self.kept: dict[int, tuple] = {}  # insertion order = recency
        self.bytes = 0

    @staticmethod
    def _size(frame: tuple) -> int:
        return sum(getattr(x, "nbytes", 0) for x in frame)

    def get(self, i: int, raw: dict, decode) -> tuple:
        self.uses[i] -= 1
        if isinstance(raw[i], Exception):
            raise raw[i]
        got = self.kept.pop(i, None)
        if got is None:
            got = decode(raw[i])  # a DecodeError propagates and nothing is kept
        else:
            self.bytes -= self._size(got)
        if self.uses[i] > 0:
            self.kept[i] = got
            self.bytes += self._size(got)
            while self.bytes > DECODED_BYTES:
                self.bytes -= self._size(self.kept.pop(next(iter(self.kept))))
        return got


class _PairStream(IterableDataset):
    def __init__(self, loader: PairLoader, epoch: int, skip: list[int], offset: int):
        super().__init__()
        self.l, self.epoch, self.skip, self.offset = loader, epoch, skip, offset

    def _decode(self, members: dict[str, bytes]) -> tuple[np.ndarray, np.ndarray, dict]:
        depth_ext = frame_members(members)
        meta = decode_member("json", members["json"])
        raw = decode_member(depth_ext, members[depth_ext])
        return decode_jpeg(members["jpg"], size=raw.shape), raw, meta  # a JPEG of another size than the depth: refused

    def _frames(self, needed: set[int]) -> dict[int, dict[str, bytes] | Exception]:
        """The members of the needed frames (one scene's), read span by span from their shards."""
        l, plan = self.l, self.l.plan
        got: dict[int, dict[str, bytes] | Exception] = {}
        by_shard: dict[str, list[int]] = {}
        for i in needed:
            by_shard.setdefault(plan.frames[i].shard, []).append(i)
        for shard, idx in by_shard.items():
            pos = {plan.frames[i].position: i for i in idx}
            span = ShardSpan(shard, min(pos), max(pos) + 1)
            try:
                for k, (key, members) in enumerate(iter_span(l.root, span)):
                    i = pos.get(span.start + k)
                    if i is not None:
                        got[i] = members if key == plan.frames[i].key else DecodeError(
                            f"{l.root / shard}: sample {span.start + k} is {key}, the index says {plan.frames[i].key}")
            except (tarfile.TarError, OSError, EOFError, ValueError) as e:
                for i in idx:
                    got.setdefault(i, DecodeError(f"unreadable shard {l.root / shard}: {e}"))
        for i in needed:
            got.setdefault(i, DecodeError(f"not found in {l.root / plan.frames[i].shard}"))
        return got

    def _sample(self, a: int, b: int, raw: dict, decoded: _Decoded, rng: np.random.Generator) -> dict:
        l = self.l
        (rgb1, d1, m1), (rgb2, d2, m2) = decoded.get(a, raw, self._decode), decoded.get(b, raw, self._decode)
        u1, u2 = float(m1.get("depth_unit", 0.001)), float(m2.get("depth_unit", 0.001))
        s = MATCH_STRIDE
        dm1, dm2 = d1.astype(np.float32) * np.float32(u1), d2.astype(np.float32) * np.float32(u2)  # metres
        K1, K2 = (np.asarray(m["intrinsics"], np.float64) for m in (m1, m2))
        T1, T2 = (np.asarray(m["camera_to_world"], np.float64).reshape(4, 4) for m in (m1, m2))
        p1, p2 = correspondences(dm1, K1, T1, dm2, K2, T2, l.max_depth_error, stride=s)
        geo1, geo2 = [], []
        v1 = augment_view(rgb1, None, l.views[0], l.resolution, rng, l.scale, normalize=l.normalize, geometry=geo1)
        v2 = augment_view(rgb2, None, l.views[1], l.resolution, rng, l.scale, normalize=l.normalize, geometry=geo2)
        return {"view1": v1["view"], "view2": v2["view"], "coords1": v1["coords"], "coords2": v2["coords"],
                "cell_match": match_cells(p1, p2, geo1[0], geo2[0], l.resolution),
                "overlap": np.float32(len(p1) * s * s / d1.size),
                "key1": l.plan.frames[a].key, "key2": l.plan.frames[b].key}

    def __iter__(self):
        l = self.l
        info = get_worker_info()
        workers = max(1, l.num_workers)
        w = ((0 if info is None else info.id) + self.offset) % workers
        pairs = l.worker_pairs(self.epoch, w)
        n_batches = len(pairs) // l.batch_size
        skip, done, batch = self.skip[w], 0, []
        if skip >= n_batches:  # this worker's part of the epoch was all delivered before the resume
            return
        start = skip * l.batch_size  # pairs of batches already seen are not read again (nor drawn: rng per pair)
        queue = pairs[start:] + pairs[:start]
        # what is lost to damage is made up from this worker's part again (as the shard stream does): each damaged
        # pair is counted once, on the first pass; it fails after MAKE_UP_PASSES extra passes. (After damage, a
        # resumed run's remaining pairs are no longer exactly the uninterrupted run's.)
        for attempt in range(1 + MAKE_UP_PASSES):
            i = 0
            while i < len(queue):
                scene = l.plan.frames[queue[i][0]].scene
                j = i
                while j < len(queue) and l.plan.frames[queue[j][0]].scene == scene:
                    j += 1
                chunk = queue[i:j]
                raw = self._frames({x for p in chunk for x in p})
                decoded = _Decoded(chunk)
                for a, b in chunk:
                    prng = np.random.default_rng([l.seed, self.epoch, a, b, attempt])
                    try:
                        batch.append(self._sample(a, b, raw, decoded, prng))
                    except (DecodeError, KeyError, ValueError) as e:
                        if attempt == 0:
                            l._skipped(f"pair {l.plan.frames[a].key} / {l.plan.frames[b].key}", e)
                        continue
                    if len(batch) == l.batch_size:
                        yield collate_pairs(batch)
                        done, batch = done + 1, []
                        if done + skip >= n_batches:
                            return
                i = j
        raise DecodeError(f"{l.root}: worker {w} made {done + skip} of its {n_batches} pair batches after "
                          f"{MAKE_UP_PASSES} extra passes over its pairs: too many undecodable frames (see the "
                          "warnings above)")


def collate_pairs(samples: list[dict]) -> dict:
    out = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0] if not k.startswith("key")}
    out["key1"], out["key2"] = [s["key1"] for s in samples], [s["key2"] for s in samples]
    return out


class PairLoader:
    """Frame-pair batches (see the module doc): DDP-aware (equal batches on every rank), epoch-aware, resumable."""

    def __init__(self, path: str | os.PathLike, split: str = "train", *, batch_size: int, resolution: int = 224,
                 seed: int = 0, num_workers: int = 0, overlap: tuple[float, float] = (0.3, 0.7),
                 max_depth_error: float = 0.05, scale=(0.08, 1.0), normalize: bool = True, rank: int | None = None,
                 world_size: int | None = None, color: str = "twist", **dataloader_kwargs):
        if batch_size < 1:
            raise ValueError(f"batch size must be >= 1, got {batch_size}")
        if not 0 <= overlap[0] <= overlap[1] <= 1:
            raise ValueError(f"overlap must be a range within [0, 1], got {overlap}")
        if color not in COLOR_MODES:
            raise ValueError(f"color must be one of {', '.join(COLOR_MODES)}, got {color!r}")
        self.views = tuple(replace(v, color=color) for v in (VIEW1, VIEW2))  # pretrain_loader's colour jitter
        self.root = ShardRoot(path)
        manifest = self.root.manifest()
        check_kind(manifest, "scannet", self.root)
        check_complete(manifest, self.root)
        bad = self.root.damaged(manifest.splits[split].shards) if split in manifest.splits else []
        for _, why in bad:
            log.warning("skipped %s", why)
        self.split, self.batch_size, self.resolution, self.seed = split, batch_size, resolution, seed
        self.num_workers, self.max_depth_error, self.scale, self.normalize = num_workers, max_depth_error, scale, normalize
        r, ws = dist_info()
        self.rank, self.world_size = (r if rank is None else rank), (ws if world_size is None else world_size)
        self.dataloader_kwargs = dataloader_kwargs
        self.left_out = [r.path for r, _ in bad]  # shards whose size is not the manifest's: no frame of theirs is paired
        self.plan = plan_pairs(self.root, split, overlap, frozenset(self.left_out))
        self.epoch, self.batches_done = 0, 0
        # each frame of a left-out shard is an anchor (one pair an epoch) lost: counted as the stream counts samples
        self._errors = multiprocessing.Value("q", sum(r.num_samples for r, _ in bad))
        if self.batches_per_epoch == 0:
            raise ValueError(f"{self.root}: split {split} has {len(self.plan.partners)} frame pairs, too few for batch "
                             f"size {batch_size} on {self.world_size} rank(s) x {max(1, num_workers)} worker(s)")

    # -- planning
    def worker_pairs(self, epoch: int, worker: int) -> list[tuple[int, int]]:
        pairs = epoch_pairs(self.plan, self.seed, epoch)
        per_rank = len(pairs) // self.world_size
        mine = pairs[self.rank * per_rank:(self.rank + 1) * per_rank]
        workers = max(1, self.num_workers)
        part = per_rank // workers
        return mine[worker * part:(worker + 1) * part]

    @property
    def batches_per_epoch(self) -> int:
        workers = max(1, self.num_workers)
        return workers * ((len(self.plan.partners) // self.world_size // workers) // self.batch_size)

    def __len__(self) -> int:
        return self.batches_per_epoch

    @property
    def errors(self) -> int:
        """Pairs skipped so far, over all workers: one per undecodable pair, and one per frame of a left-out shard."""
        return self._errors.value

    def _skipped(self, what: str, err: Exception) -> None:
        with self._errors.get_lock():
            self._errors.value += 1
        log.warning("skipped %s: %s", what, err)

    # -- iteration and resume
    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.batches_done = epoch, 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "batches_done": self.batches_done, "seed": self.seed,
                "batch_size": self.batch_size, "num_workers": self.num_workers, "world_size": self.world_size,
                "left_out": sorted(self.left_out), "stream": STREAM_VERSION}

    def load_state_dict(self, state: dict) -> None:
        """As ShardLoader.load_state_dict: the seed must match; mid-epoch the batch size, worker count, world size
        and the shards left out too."""
        self.epoch, self.batches_done = resume_position(self, state, ("batch_size", "num_workers", "world_size",
                                                                      "left_out"))

    def __iter__(self):
        workers = max(1, self.num_workers)
        d = self.batches_done
        offset = d % workers  # the next batch is due from plan worker `offset`: DataLoader worker 0 plays it
        skip = [d // workers + (1 if p < offset else 0) for p in range(workers)]
        loader = DataLoader(_PairStream(self, self.epoch, skip, offset), batch_size=None, num_workers=self.num_workers,
                            **one_thread_workers(self.dataloader_kwargs))
        for batch in loader:
            self.batches_done += 1
            yield batch
        self.epoch, self.batches_done = self.epoch + 1, 0


def pair_loader(path: str | os.PathLike, split: str = "train", **kwargs) -> PairLoader:
    """Frame pairs of one scene with their feature-cell matches, for Pri3D (see the module doc)."""
    return PairLoader(path, split, **kwargs)
