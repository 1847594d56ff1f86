"""The shard stream under both loaders: plan -> read spans -> decode + transform -> shuffle -> batch.

`ShardLoader` wraps a torch DataLoader over an IterableDataset whose workers each read their planned
spans (see plan.py), so every rank yields the same number of batches per epoch. Batches are collated in
the workers. `state_dict()` / `load_state_dict()` record (epoch, batches consumed) and a resumed loader
skips exactly the batches already seen: nothing repeated, nothing skipped.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import sys
import tarfile
import threading
from functools import partial
from typing import Any, Callable, Iterator, Literal

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..shards.decode import DecodeError
from .plan import ShardSpan, plan_worker, samples_per_rank
from .root import ShardRoot, check_complete, check_kind

log = logging.getLogger(__name__)


def dist_info() -> tuple[int, int]:
    """(rank, world_size) from torch.distributed when initialised, else RANK/WORLD_SIZE, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class ShortShard(EOFError):
    """A shard whose tar ends before the samples the manifest lists (cut at a member boundary, so the tar itself
    reads as whole): what it lacks is lost, counted and named like the rest of a damaged shard. Such a shard is not
    read again to make up for it (its first samples would come twice): the make-up passes read the other shards."""


def one_thread_workers(dataloader_kwargs: dict) -> dict:
    """DataLoader arguments with a worker_init_fn that sets up each worker for making batches: OpenCV on one
    thread (torch already is): workers are the parallelism, and OpenCV's own threads on small images only contend
    with them; and the batches' memory kept for the next batch (reuse_freed_memory). A worker_init_fn of the
    caller's still runs, after."""
    return {**dataloader_kwargs, "worker_init_fn": partial(_worker_init, dataloader_kwargs.get("worker_init_fn"))}


def _worker_init(then, worker_id: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    reuse_freed_memory()
    if then is not None:
        then(worker_id)


def reuse_freed_memory(threshold: int = 1 << 30) -> bool:
    """Keep this process's freed memory for its next allocations: an allocation under `threshold` bytes comes
    from the heap rather than a fresh mmap, and freed memory stays there. A batch of float32 views (77 MB at 224
    px, 64 samples) otherwise comes from pages mapped and zeroed anew for every batch and returned after it: with
    2 workers at 224 px the stream made 18-26% more samples/s so. For the loader's worker processes, which make
    batch after batch of one size. glibc 2.35 or later (earlier ones refuse a threshold over 32 MB); False, and
    nothing changed, where the allocator is another or refuses it."""
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # no mallopt: not glibc (macOS, musl, Windows)
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # <malloc.h>
    if not mallopt(M_MMAP_THRESHOLD, threshold):
        return False
    mallopt(M_TRIM_THRESHOLD, threshold)
    return True


_POOL_LOCK = threading.Lock()  # every BatchBuffers'


def _new_pool_lock() -> None:
    """In a forked child: a lock another thread held at the fork would stay held there."""
    global _POOL_LOCK
    _POOL_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_new_pool_lock)


class BatchBuffers:
    """Batch arrays handed out again once nothing else refers to them: a loop that lets go of each batch gets the
    same few arrays back, rather than a fresh allocation per batch (at 224 px a batch of float32 views is 77 MB,
    whose pages the kernel maps and zeroes anew each time; one core made 0.73x of the decode floor so, 0.83x
    with these). An array is reused only while this pool holds its one reference: a batch the caller still holds,
    any view of it or tensor on it (torch.from_numpy keeps a reference) keeps its array out of use. In a loader's
    worker process the batch is copied into shared memory as its queue sends it, which lets go of the array.

    What it holds: `keep` arrays of each shape and dtype (4: view1 and view2 of the batch the caller holds and of
    the next; 0: none, every array new) for each of the `shapes` shapes asked for last, so at most keep x shapes
    arrays. A batch has five shapes: after a switch from 112 to 224 px the 112 px views stay until newer shapes
    displace them (four arrays, 38.5 MB of float32 views at 64 a batch). Where all of a shape's are held, a new
    one takes the place of the oldest, which is then the holder's alone: a batch kept for good does not keep its
    arrays out of the pool's turn. A copy (pickle) starts empty; a forked worker's arrays are the parent's,
    copy-on-write, as harmless as any."""

    def __init__(self, keep: int = 4, shapes: int = 8):
        self.keep, self.shapes = keep, shapes
        self._arrays: dict[tuple, list[np.ndarray]] = {}

    def __getstate__(self) -> dict:
        return {"keep": self.keep, "shapes": self.shapes}

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state)

    def empty(self, shape: tuple[int, ...], dtype) -> np.ndarray:
        """An uninitialised array of `shape` and `dtype` that nobody else holds."""
        key = (tuple(shape), np.dtype(dtype).str)
        with _POOL_LOCK:
            arrays = self._arrays.pop(key, [])
            self._arrays[key] = arrays  # the newest shape last
            while len(self._arrays) > self.shapes:
                del self._arrays[next(iter(self._arrays))]
            for i in range(len(arrays)):
                # 2: the list's reference and getrefcount's argument. The array leaves through a local, so another
                # thread that looks before this one's caller has bound it still sees it taken
                if sys.getrefcount(arrays[i]) == 2:
                    a = arrays[i]
                    return a
            a = np.empty(shape, dtype)
            if self.keep:
                if len(arrays) >= self.keep:
                    arrays.pop(0)  # held by someone (none is free): theirs alone from now on
                arrays.append(a)
            return a

    def stack(self, arrays: list[np.ndarray]) -> np.ndarray:
        """np.stack(arrays) into an array of the pool."""
        return np.stack(arrays, out=self.empty((len(arrays), *arrays[0].shape), arrays[0].dtype))


def iter_span(root: ShardRoot, span: ShardSpan) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Samples [start, stop) of a shard; members of skipped samples are passed over without reading them. A shard
    that ends before `stop` raises ShortShard after its last sample (the manifest lists `stop` or more)."""
    with root.open(span.path) as f, tarfile.open(fileobj=f, mode="r:") as tar:
        index, key, members = -1, None, {}
        for info in tar:
            if not info.isfile():
                continue
            base, _, name = info.name.rpartition("/")
            stem, ext = name.split(".", 1)
            k = f"{base}/{stem}" if base else stem
            if k != key:
                if key is not None and index >= span.start:
                    yield key, members
                index += 1
                key, members = k, {}
                if index >= span.stop:
                    return
            if index >= span.start:
                members[ext] = tar.extractfile(info).read()
        if key is not None and span.start <= index < span.stop:
            yield key, members
        if index + 1 < span.stop:
            raise ShortShard(f"{root / span.path} ends after {index + 1} samples; the manifest lists at least "
                             f"{span.stop} (the shard was cut short or replaced)")


def resume_position(loader, state: dict, mid_epoch: tuple[str, ...]) -> tuple[int, int]:
    """(epoch, batches_done) of a loader's `state`, after checking it: the seed must be the loader's; mid-epoch so
    must each of `mid_epoch` (a shard left out of the plan now but not then, or the reverse, would permute other
    samples into the batches already seen). One ValueError line otherwise."""
    if not (isinstance(state, dict) and all(isinstance(state.get(k), int) and state[k] >= 0
                                            for k in ("epoch", "batches_done"))):
        raise ValueError("loader state: not a loader's (it needs whole numbers epoch and batches_done)")
    if state.get("seed", loader.seed) != loader.seed:
        raise ValueError(f"loader state is for seed {state['seed']}, this loader has seed {loader.seed}")
    if state["batches_done"] and state.get("stream", 1) != STREAM_VERSION:
        log.warning("loader state was taken mid-epoch by an earlier version of the stream (it drew its crops and "
                    "shuffled otherwise): the rest of epoch %d is not the one that run would have seen (some samples "
                    "may come twice, others not); later epochs are as before", state["epoch"])
    if state["batches_done"]:
        for k in mid_epoch:
            now = sorted(getattr(loader, k)) if k == "left_out" else getattr(loader, k)
            if k in state and state[k] != now:
                if k == "left_out":
                    raise ValueError(f"loader state was taken mid-epoch with the shards {state[k] or 'none'} left "
                                     f"out (missing or cut), now {now or 'none'}: the epoch's plan would differ; "
                                     "resume from an epoch boundary or restore the shards as they were")
                raise ValueError(f"loader state was taken mid-epoch with {k} {state[k]}, this loader has "
                                 f"{now}: resume with the same {k} (or from an epoch boundary)")
    return state["epoch"], state["batches_done"]


# 2: samples shuffled as read and decoded after the shuffle, each view's draws from one call (a mid-epoch state
# of version 1 resumes with a warning: the rest of its epoch differs)
STREAM_VERSION = 2
MAKE_UP_PASSES = 2  # extra passes over the rank's share a worker may read to make up for undecodable samples


class _Stream(IterableDataset):
    def __init__(self, root: ShardRoot, shards: list[tuple[str, int]], transform: Callable[[str, dict, np.random.Generator], dict],
                 collate: Callable[[list[dict]], dict], *, batch_size: int, seed: int, epoch: int, rank: int,
                 world_size: int, num_workers: int, mode: str, shuffle: bool, shuffle_buffer: int,
                 skip_batches: list[int], on_error: str, errors, worker_offset: int = 0,
                 reader: Callable[[ShardRoot, ShardSpan], Iterator[tuple[str, dict[str, bytes]]]] = iter_span):
        super().__init__()
        self.root, self.shards, self.transform, self.collate = root, shards, transform, collate
        self.reader = reader
        self.batch_size, self.seed, self.epoch = batch_size, seed, epoch
        self.rank, self.world_size, self.num_workers = rank, world_size, num_workers
        self.mode, self.shuffle, self.shuffle_buffer = mode, shuffle, shuffle_buffer
        self.skip_batches, self.on_error, self.worker_offset = skip_batches, on_error, worker_offset
        self.errors = errors  # a shared counter (multiprocessing.Value) of samples skipped, over all workers

    def worker_batches(self, worker: int) -> int:
        per_rank = samples_per_rank(sum(n for _, n in self.shards), self.world_size, self.mode)
        n = per_rank // self.num_workers + (worker < per_rank % self.num_workers)
        return n // self.batch_size

    def __iter__(self):
        info = get_worker_info()
        # DataLoader worker i plays plan worker (i + offset) % W: a resumed loader restarts its round-robin
        # at worker 0, while the batch due next comes from plan worker `offset`.
        w = ((0 if info is None else info.id) + self.worker_offset) % self.num_workers
        plan = dict(seed=self.seed, epoch=self.epoch, rank=self.rank, world_size=self.world_size,
                    num_workers=self.num_workers, mode=self.mode, shuffle=self.shuffle)
        own = plan_worker(self.shards, worker=w, **plan)
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, w])
        n_batches = self.worker_batches(w)
        if n_batches == 0:  # a share smaller than one batch: this worker yields nothing (its part is dropped)
            return
        # Samples lost to damage are made up for from the rank's whole share (this worker's part first, then the
        # others'), so the policy is the same for any worker count: skip and count each damaged sample once (on
        # the pass over its own worker's part), and fail when a pass over the whole share decodes nothing or when
        # MAKE_UP_PASSES passes over it have not made up the loss (most of the share is undecodable).
        share = own + [s for k in range(1, self.num_workers)
                       for s in plan_worker(self.shards, worker=(w + k) % self.num_workers, **plan)]
        skip = self.skip_batches[w]
        batch: list[dict] = []
        done, first, passes = 0, True, 0
        self._broken: set[str] = set()  # shards whose tar failed or ended early: not read again to make up
        while True:
            produced = 0
            spans = own if first else [s for s in share if s.path not in self._broken]
            # shuffled as read (encoded members: a sixth of the decoded views' bytes in the buffer), then decoded
            # and augmented just before batching, while the views are still in the cache for collate
            samples = self._read(spans, count=first)
            if self.shuffle and self.shuffle_buffer > 1:
                samples = _shuffled(samples, self.shuffle_buffer, rng)
            for where, key, members in samples:
                try:
                    s = self.transform(key, members, rng)
                except (DecodeError, KeyError, ValueError) as e:
                    self._skipped(f"{key} in {where}", e, count=first)
                    continue
                produced += 1
                batch.append(s)
                if len(batch) == self.batch_size:
                    if done >= skip:
                        yield self.collate(batch)
                    done += 1
                    batch = []
                    if done == n_batches:
                        return
            if produced == 0 and not first:
                raise DecodeError(f"{self.root}: no decodable sample in rank {self.rank}'s share of the split "
                                  f"({len(share)} shard spans; see the warnings above)")
            passes += not first
            if passes == MAKE_UP_PASSES:
                raise DecodeError(f"{self.root}: worker {w} made {done} of its {n_batches} batches after "
                                  f"{MAKE_UP_PASSES} extra passes over rank {self.rank}'s share: most of it is "
                                  "undecodable (see the warnings above)")
            first = False

    def _skipped(self, what: str, err: Exception, n: int = 1, count: bool = True) -> None:
        if self.on_error == "raise":
            raise DecodeError(f"{what}: {err}") from None
        if not count:  # met again while making up for lost samples: already counted and reported
            return
        with self.errors.get_lock():
            self.errors.value += n
        log.warning("skipped %s: %s", what, err)

    def _read(self, spans: list[ShardSpan], count: bool = True) -> Iterator[tuple[str, str, dict]]:
        """(the shard, key, members) of each sample of the spans, in order; a shard that fails to read loses its
        rest (skipped and counted)."""
        for span in spans:
            seen = 0
            where = self.root / span.path
            try:
                for key, members in self.reader(self.root, span):
                    seen += 1
                    yield where, key, members
            except (tarfile.TarError, EOFError, OSError) as e:  # a truncated or damaged shard: its rest is lost
                self._broken.add(span.path)
                self._skipped(f"the rest of {where} (after {seen} samples)", e,
                              max(1, span.stop - span.start - seen), count=count)


def _shuffled(it: Iterator[dict], size: int, rng: np.random.Generator) -> Iterator[dict]:
    buf: list[dict] = []
    for x in it:
        if len(buf) < size:
            buf.append(x)
            continue
        i = int(rng.integers(len(buf)))
        yield buf[i]
        buf[i] = x
    while buf:
        yield buf.pop(int(rng.integers(len(buf))))


class ShardLoader:
    """An epoch-aware, resumable loader over one split of a dpr-data output.

    Iterating yields `batches_per_epoch` batches for this rank; call `set_epoch(e)` (or let it advance:
    each full pass increments the epoch). Epoch length in samples per rank: see plan.py. `reader` replaces the
    tar reader (iter_span) with another source of the same samples in the same order (BC's cached features: the
    same plan and shuffle, no shard read).
    """

    def __init__(self, path: str | os.PathLike, split: str, transform, collate, *, batch_size: int, seed: int = 0,
                 num_workers: int = 0, mode: Literal["drop", "pad"] = "drop", shuffle: bool = True,
                 shuffle_buffer: int = 256, on_error: Literal["skip", "raise"] = "skip", rank: int | None = None,
                 world_size: int | None = None, kind: str | None = None, reader=None, **dataloader_kwargs: Any):
        self.root = ShardRoot(path)
        self.reader = reader or iter_span  # (root, span) -> (key, members) of the span's samples, in order
        self.manifest = self.root.manifest()
        check_kind(self.manifest, kind, self.root)
        check_complete(self.manifest, self.root)
        if split not in self.manifest.splits or not self.manifest.splits[split].shards:
            raise ValueError(f"{self.root}: no shards for split {split!r} (has: {', '.join(self.manifest.splits)})")
        self.split = split
        if on_error not in ("skip", "raise"):
            raise ValueError(f"on_error must be 'skip' or 'raise', got {on_error!r}")
        records = self.manifest.splits[split].shards
        bad = self.root.damaged(records)
        if bad and on_error == "raise":
            raise DecodeError(bad[0][1])
        for _, why in bad:
            log.warning("skipped %s", why)
        left_out = {id(r) for r, _ in bad}
        self.shards = [(s.path, s.num_samples) for s in records if id(s) not in left_out]
        self.left_out = [r.path for r, _ in bad]  # shards whose size is not the manifest's: not in any epoch's plan
        if not self.shards:
            raise DecodeError(f"{self.root}: every shard of split {split!r} is missing or damaged ({bad[0][1]})")
        r, ws = dist_info()
        self.rank, self.world_size = (r if rank is None else rank), (ws if world_size is None else world_size)
        self.transform, self.collate = transform, collate
        self.batch_size, self.seed, self.num_workers, self.mode = batch_size, seed, num_workers, mode
        self.shuffle, self.shuffle_buffer, self.on_error = shuffle, shuffle_buffer, on_error
        self.dataloader_kwargs = dataloader_kwargs
        self.epoch, self.batches_done = 0, 0
        if batch_size < 1:
            raise ValueError(f"batch size must be >= 1, got {batch_size}")
        if mode not in ("drop", "pad"):
            raise ValueError(f"mode must be 'drop' or 'pad', got {mode!r}")
        self._errors = multiprocessing.Value("q", sum(r.num_samples for r, _ in bad))
        if self.batches_per_epoch == 0:
            raise ValueError(f"{self.root}: split {split} has too few samples for batch size {batch_size} "
                             f"on {self.world_size} rank(s) x {max(1, num_workers)} worker(s)")

    @property
    def samples_per_epoch(self) -> int:
        """Samples this rank yields per epoch: batches_per_epoch x batch_size. The rank's share (plan.py:
        floor or ceil of N / world_size) is split over the workers and each drops its last partial batch."""
        return self.batches_per_epoch * self.batch_size

    @property
    def errors(self) -> int:
        """Samples skipped as undecodable so far, over all epochs and DataLoader workers of this loader (a
        damaged shard counts the samples it lost; a shard left out of the plan for its size, all of its samples)."""
        return int(self._errors.value)

    def _dataset(self, skip: list[int], offset: int = 0) -> _Stream:
        return _Stream(self.root, self.shards, self.transform, self.collate, batch_size=self.batch_size, seed=self.seed,
                       epoch=self.epoch, rank=self.rank, world_size=self.world_size,
                       num_workers=max(1, self.num_workers), mode=self.mode, shuffle=self.shuffle,
                       shuffle_buffer=self.shuffle_buffer, skip_batches=skip, on_error=self.on_error,
                       worker_offset=offset, errors=self._errors, reader=self.reader)

    @property
    def batches_per_epoch(self) -> int:
        ds = self._dataset([0] * max(1, self.num_workers))
        return sum(ds.worker_batches(w) for w in range(max(1, self.num_workers)))

    def __len__(self) -> int:
        return self.batches_per_epoch

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.batches_done = epoch, 0

    def _skips(self) -> tuple[list[int], int]:
        """Batches each plan worker already delivered (torch's DataLoader takes them round-robin, passing over
        exhausted workers), and the worker whose batch comes next."""
        W = max(1, self.num_workers)
        ds = self._dataset([0] * W)
        left = [ds.worker_batches(w) for w in range(W)]
        taken = [0] * W
        w, k = 0, 0
        while k < self.batches_done:
            if left[w] > taken[w]:
                taken[w] += 1
                k += 1
            w = (w + 1) % W
        return taken, w

    def __iter__(self):
        skip, offset = self._skips()
        loader = DataLoader(self._dataset(skip, offset), batch_size=None, num_workers=self.num_workers,
                            **one_thread_workers(self.dataloader_kwargs))
        for batch in loader:
            self.batches_done += 1
            yield batch
        self.epoch, self.batches_done = self.epoch + 1, 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "batches_done": self.batches_done, "seed": self.seed,
                "batch_size": self.batch_size, "num_workers": self.num_workers, "world_size": self.world_size,
                "mode": self.mode, "left_out": sorted(self.left_out), "stream": STREAM_VERSION}

    def load_state_dict(self, state: dict) -> None:
        """Resume where `state` was taken. The seed must match; mid-epoch the batch size, worker count, world
        size, mode and the shards left out must too (they decide which samples were already seen); at an epoch
        boundary they may change."""
        self.epoch, self.batches_done = resume_position(self, state, ("batch_size", "num_workers", "world_size",
                                                                      "mode", "left_out"))
