"""The options of `dpr-data build-scannet`, as a frozen dataclass (the CLI is generated from it)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Literal

from tyro.conf import Positional

from ..errors import ConfigError
from ..storage import check_in_process, location
from .splits import SPLITS


@dataclass(frozen=True)
class BuildScanNetConfig:
    """Turn a ScanNet download (or scans exported by ScanNet's reader) into WebDataset shards of aligned RGB + depth."""

    source: Positional[str]
    """ScanNet root: SOURCE/scans/<scene>/<scene>.sens (and SOURCE/scans_test/); exported scene folders also work.
    A folder or an fsspec URL (s3://bucket/scannet, gs://..., file://...); a .sens on a store is read by ranges."""
    out: Positional[str]
    """Output folder: manifest.json, index.parquet, <split>/scannet-<split>-NNNNNN.tar. A URL (s3://...): built in
    a local work folder ($DPR_WORK_DIR, default ~/.cache/dpr/outputs) and published there when complete."""
    frame_skip: int = 10
    """Keep frames 0, k, 2k, ... of each scan (10: about 240K frames over ScanNet)."""
    max_invalid_depth: float = 0.5
    """Drop a frame whose depth is invalid (0) in more than this fraction of its pixels."""
    size: str = "320x240"
    """Stored WIDTHxHEIGHT of RGB and depth, both in the depth camera's grid."""
    jpeg_quality: int = 90
    """JPEG quality of the stored RGB."""
    depth_codec: Literal["png", "zstd"] = "png"
    """Lossless coding of the stored depth: png (depth.png, 16-bit PNG) or zstd (depth.npy.zst, a .npy under
    Zstandard: smaller and faster to decode; the same values)."""
    fraction: float = 1.0
    """Keep this deterministic fraction of scenes (seeded hash of the scene id; nested across fractions)."""
    fraction_seed: int = 0
    """Seed of the --fraction hash."""
    split: Literal["train", "val", "test"] | None = None
    """Split for scenes in none of ScanNet's official lists (default: report and skip them)."""
    shard_max_samples: int = 2000
    """At most this many samples per shard."""
    shard_max_bytes: int = 256 * 2**20
    """At most this many bytes per shard (tar headers included)."""
    workers: int = 0
    """Worker processes, or Ray tasks at once (0: all cores). The shards are byte-identical whatever this is."""
    engine: Literal["local", "ray"] = "local"
    """Where the chunks are encoded: this machine's processes, or Ray tasks (the `.[ray]` extra); same bytes."""
    ray_address: str | None = None
    """--engine ray: the cluster (HOST:PORT, ray://HOST:PORT, auto; else RAY_ADDRESS; else a local Ray)."""
    on_error: Literal["continue", "fail"] = "continue"
    """On a bad scene: record it and build the others (exit non-zero at the end), or stop at once."""
    overwrite: bool = False
    """Replace an output folder that was built with other options."""
    progress: bool = True
    """Show a progress bar (frames, frames/s)."""

    def __post_init__(self) -> None:
        if self.frame_skip < 1:
            raise ConfigError(f"--frame-skip must be >= 1, got {self.frame_skip}")
        if not 0.0 <= self.max_invalid_depth <= 1.0:
            raise ConfigError(f"--max-invalid-depth must be in [0, 1], got {self.max_invalid_depth}")
        w, h = self.out_size  # validates
        object.__setattr__(self, "size", f"{w}x{h}")  # one spelling (320X240 is 320x240): the manifest and reruns compare it
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"--jpeg-quality must be in [1, 100], got {self.jpeg_quality}")
        if not 0.0 < self.fraction <= 1.0:
            raise ConfigError(f"--fraction must be in (0, 1], got {self.fraction}")
        if self.split is not None and self.split not in SPLITS:
            raise ConfigError(f"--split must be one of {SPLITS}, got {self.split!r}")
        if self.shard_max_samples < 1 or self.shard_max_bytes < 1:
            raise ConfigError("--shard-max-samples and --shard-max-bytes must be positive")
        if self.workers < 0:
            raise ConfigError(f"--workers must be >= 0, got {self.workers}")
        if why := check_in_process(self.source, self.workers, self.engine, "SOURCE"):
            raise ConfigError(why)

    @property
    def out_size(self) -> tuple[int, int]:
        try:
            w, h = (int(v) for v in self.size.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--size must be WIDTHxHEIGHT, e.g. 320x240, got {self.size!r}") from None
        if not (8 <= w <= 4096 and 8 <= h <= 4096):
            raise ConfigError(f"--size {self.size}: each side must be in [8, 4096]")
        return w, h

    @property
    def num_workers(self) -> int:
        return self.workers or len(os.sched_getaffinity(0))

    def output_config(self) -> dict:
        """The options that decide what is written: a rerun resumes only if these are equal."""
        d = asdict(self)
        for k in ("out", "workers", "engine", "ray_address", "on_error", "overwrite", "progress"):
            d.pop(k)
        d["source"] = location(self.source)
        if d["depth_codec"] == "png":  # builds from before the option hold PNG depth and do not name it
            d.pop("depth_codec")
        return d
