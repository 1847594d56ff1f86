"""Benchmark of the pretraining stream against the decode floor and a naive webdataset pipeline.

    python pipelines/benchmarks/bench_loaders.py [--frames 400] [--resolution 224] [--batch-size 64]

Source: build-scannet shards of a make-sample source (320x240 JPEG + 16-bit depth PNG), and the same frames built
with --depth-codec zstd (depth.npy.zst). All run in this process, one core, over the same samples, in this one run:
- decode floor: decoding each sample's JPEG and depth PNG, nothing else;
- dpr: `pretrain_loader` (num_workers=0): two augmented views, boxes, pooled depth, collated;
- naive: `webdataset.WebDataset(...).decode("torchrgb")` (its default handlers; depth comes out 8-bit) and per-sample
  torchvision transforms for the two views (the BYOL recipe), collated by torch's default_collate.
Targets: dpr >= 70% of the floor, >= 2x the naive pipeline; on depth with sensor-like noise (make-sample
--depth-noise sensor) and zstd depth, the default transform >= 1.0x the PNG decode floor at 112 px and >= 0.8x
at 224 px: those rows are measured in turn, a batch at a time (`interleaved`), so the machine's drift falls on
all of them alike. Also: augment="device" (the CPU does the
geometry; colour jitter, blur, solarize and normalising run batched in torch on the training device),
augment="device-decode" (the CPU decodes only the depth PNG; JPEG decode, crops, depth pooling and the photometric
half run on the device: nvjpeg with --device cuda) and 2 workers.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from dpr_data.tables import print_table


def make_shards(work: Path, frames: int, depth_codec: str = "png", depth_noise: str = "none") -> Path:
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig
    from dpr_data.scannet.sample import make_sample

    noise = "" if depth_noise == "none" else f"-{depth_noise}"
    out = work / (f"shards-{frames}{noise}" if depth_codec == "png" else f"shards-{frames}{noise}-{depth_codec}")
    if (out / "manifest.json").exists():
        return out
    src = work / f"source-{frames}{noise}"
    if not (src / "scans").is_dir():
        shutil.rmtree(src, ignore_errors=True)
        make_sample(src, frames=frames, scenes={"scene0000_00": "train", "scene0001_00": "train"}, unique_frames=40,
                    depth_noise=depth_noise)
    build_scannet(BuildScanNetConfig(source=src, out=out, frame_skip=1, max_invalid_depth=1.0, depth_codec=depth_codec,
                                     progress=False))
    return out


def shard_urls(out: Path) -> list[str]:
    from dpr_data.shards.manifest import read_manifest

    return [str(out / s.path) for s in read_manifest(out).splits["train"].shards]


def floor(out: Path, n: int) -> float:
    """samples/s of the decode floor over the first n samples."""
    chunks, t = floor_chunks(out, 1), time.perf_counter()
    for _ in range(n):
        next(chunks)
    return n / (time.perf_counter() - t)


def depth_bytes(*outs: Path) -> str:
    """Mean bytes of the depth member per frame of each build (its coding named)."""
    from dpr_data.shards.depth_codec import depth_member
    from dpr_data.shards.writer import iter_tar_samples

    parts = []
    for out in outs:
        sizes = [len(m[depth_member(m)]) for url in shard_urls(out) for _, m in iter_tar_samples(url)]
        ext = depth_member(next(iter_tar_samples(shard_urls(out)[0]))[1])
        parts.append(f"{ext} {sum(sizes) / len(sizes) / 1000:.1f} KB")
    return ", ".join(parts)


def floor_chunks(out: Path, chunk: int):
    """The decode floor as a generator: each next() decodes `chunk` more samples (JPEG + depth member), in a loop."""
    import cv2

    from dpr_data.shards.decode import decode_member
    from dpr_data.shards.depth_codec import depth_member
    from dpr_data.shards.writer import iter_tar_samples

    cv2.setNumThreads(1)
    k = 0
    while True:
        for url in shard_urls(out):
            for _, m in iter_tar_samples(url):
                decode_member("jpg", m["jpg"])
                ext = depth_member(m)
                decode_member(ext, m[ext])
                k += 1
                if k % chunk == 0:
                    yield chunk


def loader_chunks(out: Path, resolution: int, batch: int, normalize: bool = True, color: str = "twist"):
    """dpr's pretrain_loader (one process) as a generator: each next() makes one more batch, epoch after epoch."""
    import cv2
    import torch

    from dpr_data.loaders import pretrain_loader

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    L = pretrain_loader(out, "train", batch_size=batch, resolution=resolution, normalize=normalize, color=color)
    while True:
        for b in L:
            yield len(b["key"])


def interleaved(pipelines: dict, n: int) -> dict[str, float]:
    """samples/s of each pipeline (name -> generator of chunk sizes), run in turn a chunk at a time until each
    has done n samples: a machine that slows down or speeds up does so for all of them alike."""
    done = {k: 0 for k in pipelines}
    secs = {k: 0.0 for k in pipelines}
    for g in pipelines.values():  # warm: imports, page cache, the first batch's set-up
        next(g)
    while min(done.values()) < n:
        for k, g in pipelines.items():
            t = time.perf_counter()
            done[k] += next(g)
            secs[k] += time.perf_counter() - t
    return {k: done[k] / secs[k] for k in pipelines}


def ours(out: Path, n: int, resolution: int, batch: int, workers: int, augment: str = "loader",
         finish: bool = False, device: str = "cpu", normalize: bool = True) -> float:
    """dpr's loader; `finish` also runs the device half (FinishViews: normalising uint8 views, PhotometricAugment,
    or DeviceViews for augment="device-decode") on `device`, synchronised."""
    import cv2
    import torch

    from dpr_data.loaders import FinishViews, pretrain_loader

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    L = pretrain_loader(out, "train", batch_size=batch, resolution=resolution, num_workers=workers, augment=augment,
                        normalize=normalize)
    views = FinishViews()
    t, k = time.perf_counter(), 0
    for b in L:
        k += len(b["key"])
        if finish:
            views(b, device, resolution)
        if finish and device.startswith("cuda"):
            torch.cuda.synchronize()
        if k >= n:
            break
    return k / (time.perf_counter() - t)


def naive(out: Path, n: int, resolution: int, batch: int) -> float:
    import torch
    import webdataset as wds
    from torch.utils.data import default_collate
    from torchvision import transforms as T

    torch.set_num_threads(1)
    normalize = T.Normalize([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])

    def view(blur_p, solarize_p):
        return T.Compose([
            T.RandomResizedCrop(resolution, scale=(0.08, 1.0)), T.RandomHorizontalFlip(),
            T.RandomApply([T.ColorJitter(0.4, 0.4, 0.2, 0.1)], p=0.8), T.RandomGrayscale(p=0.2),
            T.RandomApply([T.GaussianBlur(int(0.1 * resolution) | 1, (0.1, 2.0))], p=blur_p),
            T.RandomSolarize(0.5, p=solarize_p), normalize,
        ])

    v1, v2 = view(1.0, 0.0), view(0.1, 0.2)
    ds = wds.WebDataset(shard_urls(out), shardshuffle=False).decode("torchrgb")
    t, k, buf = time.perf_counter(), 0, []
    for s in ds:
        img = s["jpg"]
        buf.append({"view1": v1(img), "view2": v2(img), "depth": s["depth.png"]})
        k += 1
        if len(buf) == batch:
            default_collate(buf)
            buf = []
        if k >= n:
            break
    return k / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=400, help="frames per scene (2 scenes)")
    ap.add_argument("--resolution", type=int, default=224)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--work", type=Path, default=Path("bench_out/loaders"))
    ap.add_argument("--device", default="cpu", help="where the device halves run (cuda on a GPU machine)")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    out = make_shards(a.work, a.frames)
    zst = make_shards(a.work, a.frames, "zstd")  # the same frames, depth as depth.npy.zst
    n = (2 * a.frames - 20) // a.batch_size * a.batch_size
    ours(out, a.batch_size, a.resolution, a.batch_size, 0)  # warm the page cache and imports
    r, b = a.resolution, a.batch_size
    rows = {
        "floor": ("decode floor (JPEG + depth PNG only)", floor(out, n)),
        "dpr": ("dpr pretrain_loader, 1 process", ours(out, n, r, b, 0)),
        "u8": ("dpr pretrain_loader normalize=False (uint8 views)", ours(out, n, r, b, 0, normalize=False)),
        "u8+": (f"  + normalising on {a.device}", ours(out, n, r, b, 0, "loader", True, a.device, False)),
        "naive": ("naive: webdataset .decode + torchvision transforms", naive(out, n, r, b)),
        "dev": ("dpr pretrain_loader augment=device: CPU loader part", ours(out, n, r, b, 0, "device")),
        "dev+": (f"  + PhotometricAugment on {a.device}", ours(out, n, r, b, 0, "device", True, a.device)),
        "dd": ("dpr pretrain_loader augment=device-decode: CPU loader part", ours(out, n, r, b, 0, "device-decode")),
        "dd+": (f"  + DeviceViews (decode, crops, pooling, photometric) on {a.device}",
                ours(out, n, r, b, 0, "device-decode", True, a.device)),
        "zfloor": ("decode floor, zstd depth (JPEG + depth.npy.zst)", floor(zst, n)),
        "z": ("dpr pretrain_loader on zstd depth, 1 process", ours(zst, n, r, b, 0)),
        "zu8": ("dpr pretrain_loader normalize=False on zstd depth", ours(zst, n, r, b, 0, normalize=False)),
        "zdd": ("dpr augment=device-decode on zstd depth: CPU loader part", ours(zst, n, r, b, 0, "device-decode")),
        "w2": ("dpr pretrain_loader, 2 workers", ours(out, n, r, b, 2)),
        "w2u8": ("dpr pretrain_loader normalize=False, 2 workers", ours(out, n, r, b, 2, normalize=False)),
        "w2dev": ("dpr pretrain_loader augment=device, 2 workers", ours(out, n, r, b, 2, "device")),
    }
    noisy, noisy_z = make_shards(a.work, a.frames, "png", "sensor"), make_shards(a.work, a.frames, "zstd", "sensor")
    targets = interleaved({
        "floor": floor_chunks(noisy, b), "z": loader_chunks(noisy_z, r, b), "zu8": loader_chunks(noisy_z, r, b, False),
        "zhsv": loader_chunks(noisy_z, r, b, color="hsv"), "png": loader_chunks(noisy, r, b),
        "sfloor": floor_chunks(out, b), "sz": loader_chunks(zst, r, b),
    }, 3 * n)
    base = rows["dpr"][1]
    print(f"{n} samples of 320x240, two {r}px views each, batch {b}")
    print_table(["pipeline", "samples/s", "dpr / this"], [[name, f"{sps:.1f}", f"{base / sps:.2f}x"]
                                                          for name, sps in rows.values()])
    pct = {k: f"{100 * v[1] / rows['floor'][1]:.0f}%" for k, v in rows.items()}
    print(f"of the (PNG) decode floor: zstd depth: dpr {pct['z']}, uint8 views {pct['zu8']}, augment=device-decode "
          f"{pct['zdd']}; one core at {rows['z'][1]:.0f} pairs/s beside the 625/core one H100 needs")
    t, fl, sfl = targets, targets["floor"], targets["sfloor"]
    print(f"\nTargets, one core, {r}px, measured in turn batch by batch ({3 * n} samples each):")
    print_table(["pipeline", "samples/s", "of its floor"], [
        ["decode floor, sensor-like depth (JPEG + depth PNG)", f"{fl:.1f}", "1.00x"],
        ["dpr pretrain_loader, zstd depth (the default transform)", f"{t['z']:.1f}", f"{t['z'] / fl:.2f}x"],
        ["  normalize=False (uint8 views: what dpr-train pretrain uses)", f"{t['zu8']:.1f}", f"{t['zu8'] / fl:.2f}x"],
        ["  color=hsv (torchvision's clamped steps)", f"{t['zhsv']:.1f}", f"{t['zhsv'] / fl:.2f}x"],
        ["dpr pretrain_loader, PNG depth", f"{t['png']:.1f}", f"{t['png'] / fl:.2f}x"],
        ["decode floor, smooth depth (the sample as rendered)", f"{sfl:.1f}", "1.00x"],
        ["dpr pretrain_loader, zstd depth, smooth", f"{t['sz']:.1f}", f"{t['sz'] / sfl:.2f}x"],
    ])
    print(f"one core at {t['z']:.0f} pairs/s (sensor-like depth, zstd) beside the 625/core one H100 needs; "
          f"depth bytes per frame: {depth_bytes(noisy, noisy_z)}")
    print(f"of the decode floor: dpr {pct['dpr']}, uint8 views {pct['u8']}, augment=device {pct['dev']}, "
          f"augment=device-decode {pct['dd']} (their device halves then run batched on the GPU); "
          f"{base / rows['naive'][1]:.2f}x the naive pipeline")


if __name__ == "__main__":
    sys.exit(main())
