"""Lossless codings of 16-bit depth, measured on the frames build-scannet writes: bytes per frame and decode time.

    python pipelines/benchmarks/bench_depth_codecs.py [--frames 48] [--repeat 20]

Depth: the depth.png members of build-scannet shards of a make-sample source (320x240 uint16 millimetres), as
rendered (smooth planes: the sample's ray caster) and with sensor-like noise added (below), since real sensor
depth, whose noise PNG compresses badly, is what users build. One core, one process, every candidate over the
same frames in this one run; each decode is checked bit for bit against the frame.

Sensor-like noise: dpr_data.scannet.sample.sensor_noise (what `dpr-data make-sample --depth-noise sensor`
renders), a Kinect/Structure-class structured-light model, applied to the built 320x240 frames.

Candidates: PNG through OpenCV (zlib level 1, the builder's, and 3); zstd (python-zstandard) over the raw
bytes, over a .npy (its header names shape and dtype), over the bytes split into high and low planes, and over the row-wise difference split so; Blosc2 (its
own self-describing frame: shape and dtype inside) with zstd or lz4 after a shuffle, a bit shuffle or a
byte delta; numcodecs' Zstd after a Delta (zarr's).
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from bench_loaders import make_shards, shard_urls  # a sibling script: python puts its folder on the path

from dpr_data.scannet.sample import sensor_noise  # noqa: E402
from dpr_data.tables import print_table


def load_depth(frames: int, work: Path) -> list[np.ndarray]:
    from dpr_data.shards.decode import decode_member
    from dpr_data.shards.writer import iter_tar_samples

    return [decode_member("depth.png", m["depth.png"]) for url in shard_urls(make_shards(work, frames))
            for _, m in iter_tar_samples(url)]


def _npy(a: np.ndarray) -> bytes:
    f = io.BytesIO()
    np.save(f, a, allow_pickle=False)
    return f.getvalue()


def _planes(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a.view(np.uint8).reshape(-1, 2).T).tobytes()


def _unplanes(b: bytes, shape) -> np.ndarray:
    return np.ascontiguousarray(np.frombuffer(b, np.uint8).reshape(2, -1).T).view(np.uint16).reshape(shape)


def candidates():
    import blosc2
    import numcodecs
    import zstandard

    from dpr_data.shards.decode import decode_member
    from dpr_data.shards.depth_codec import encode_depth

    zc1, zc3, zd = zstandard.ZstdCompressor(level=1), zstandard.ZstdCompressor(level=3), zstandard.ZstdDecompressor()

    def png(level):
        return (lambda a: cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes(),
                lambda b, shape: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED))

    def b2(codec, filt, level=1):
        cp = {"codec": codec, "clevel": level, "filters": [filt], "filters_meta": [0], "typesize": 2, "nthreads": 1}
        return (lambda a: blosc2.pack_array2(a, cparams=cp), lambda b, shape: blosc2.unpack_array2(b))

    def delta_rows(a):
        return np.diff(a, axis=1, prepend=np.zeros((a.shape[0], 1), a.dtype))  # uint16 wraps: exact inverse

    nc = numcodecs.Zstd(level=1)
    ncd = numcodecs.Delta(dtype="<u2")
    blosc2.set_nthreads(1)
    return {
        "png (zlib 1, the builder's)": png(1),
        "png (zlib 3)": png(3),
        "zstd 1, raw": (lambda a: zc1.compress(a.tobytes()),
                        lambda b, shape: np.frombuffer(zd.decompress(b), np.uint16).reshape(shape)),
        "zstd 3, raw": (lambda a: zc3.compress(a.tobytes()),
                        lambda b, shape: np.frombuffer(zd.decompress(b), np.uint16).reshape(shape)),
        "zstd 1, .npy (shape and dtype inside)": (lambda a: zc1.compress(_npy(a)),
                                                  lambda b, shape: np.load(io.BytesIO(zstandard.decompress(b)))),
        "zstd 3, .npy": (lambda a: zc3.compress(_npy(a)),
                         lambda b, shape: np.load(io.BytesIO(zstandard.decompress(b)))),
        "dpr's depth.npy.zst (encode_depth / decode_member)": (
            lambda a: encode_depth(a, "zstd")[1], lambda b, shape: decode_member("depth.npy.zst", b)),
        "zstd 1, byte planes": (lambda a: zc1.compress(_planes(a)), lambda b, shape: _unplanes(zd.decompress(b), shape)),
        "zstd 3, byte planes": (lambda a: zc3.compress(_planes(a)), lambda b, shape: _unplanes(zd.decompress(b), shape)),
        "zstd 1, row delta + planes": (
            lambda a: zc1.compress(_planes(delta_rows(a))),
            lambda b, shape: np.cumsum(_unplanes(zd.decompress(b), shape), axis=1, dtype=np.uint16)),
        "blosc2 zstd 1, shuffle": b2(blosc2.Codec.ZSTD, blosc2.Filter.SHUFFLE),
        "blosc2 zstd 1, bitshuffle": b2(blosc2.Codec.ZSTD, blosc2.Filter.BITSHUFFLE),
        "blosc2 zstd 1, bytedelta": b2(blosc2.Codec.ZSTD, blosc2.Filter.BYTEDELTA),
        "blosc2 zstd 3, shuffle": b2(blosc2.Codec.ZSTD, blosc2.Filter.SHUFFLE, 3),
        "blosc2 lz4 5, shuffle": b2(blosc2.Codec.LZ4, blosc2.Filter.SHUFFLE, 5),
        "numcodecs Delta + Zstd 1": (lambda a: nc.encode(ncd.encode(a)),
                                     lambda b, shape: ncd.decode(nc.decode(b)).reshape(shape)),
    }


def measure(depth: list[np.ndarray], repeat: int) -> list[dict]:
    rows = []
    for name, (enc, dec) in candidates().items():
        blobs = [enc(d) for d in depth]
        for d, b in zip(depth, blobs):
            back = dec(b, d.shape)
            assert back.dtype == np.uint16 and np.array_equal(back, d), f"{name}: not lossless"
        t = time.perf_counter()
        for d in depth:
            enc(d)
        t_enc = (time.perf_counter() - t) / len(depth)
        best = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            for d, b in zip(depth, blobs):
                dec(b, d.shape)
            best = min(best, (time.perf_counter() - t) / len(depth))
        rows.append({"coding": name, "bytes": float(np.mean([len(b) for b in blobs])), "decode_ms": best * 1e3,
                     "encode_ms": t_enc * 1e3})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeat", type=int, default=20, help="decode passes over the frames; the fastest is kept")
    ap.add_argument("--work", type=Path, default=None, help="where the sample shards are built (default: a temp dir)")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    work = a.work or Path(tempfile.mkdtemp(prefix="bench_depth_"))
    smooth = load_depth(a.frames, work)
    rng = np.random.default_rng(0)
    noisy = [sensor_noise(d, rng) for d in smooth]
    for title, depth in (("rendered (smooth)", smooth), ("sensor-like noise", noisy)):
        rows = measure(depth, a.repeat)
        png = rows[0]
        print(f"\n{len(depth)} frames {depth[0].shape[1]}x{depth[0].shape[0]}, {title}; one core; ratios against "
              "the builder's PNG, this run")
        print_table(["coding", "bytes/frame", "x PNG size", "decode ms", "decode x faster", "encode ms"],
                    [[r["coding"], f"{r['bytes']:.0f}", f"{r['bytes'] / png['bytes']:.2f}", f"{r['decode_ms']:.3f}",
                      f"{png['decode_ms'] / r['decode_ms']:.1f}", f"{r['encode_ms']:.3f}"] for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
