"""The lossless codings of 16-bit depth members, chosen at build time (`build-scannet --depth-codec`).

- `png` (the default): `depth.png`, a 16-bit grey PNG (zlib level 1). Every image tool reads it; the Hugging Face
  viewer shows it.
- `zstd`: `depth.npy.zst`, a NumPy .npy file (its header names dtype and shape) compressed by Zstandard (level 3,
  with zstd's content checksum, as a PNG has its CRCs).
  Measured by pipelines/bench_depth_codecs.py on 320x240 frames, one core: 0.65x the PNG's bytes on depth with
  sensor-like noise and 0.80x on the smooth sample, decoded 4-8x faster. Reading it anywhere takes numpy and a
  zstd decoder (python-zstandard; Python 3.14's compression.zstd):

      np.load(io.BytesIO(zstandard.decompress(sample["depth.npy.zst"])))

Both hold the same uint16 values, bit for bit (tested).
"""

from __future__ import annotations

import io

import numpy as np

CODECS = ("png", "zstd")
MEMBERS = {"png": "depth.png", "zstd": "depth.npy.zst"}
DEPTH_MEMBERS = tuple(MEMBERS.values())
PNG_COMPRESSION = 1  # zlib level of the depth PNG: 1 is ~3x faster to write than 3, ~8% larger
ZSTD_LEVEL = 3
MAX_DECODED_BYTES = 256 * 2**20  # a frame claiming more than this is damaged (or hostile), not decoded


class DepthCodecError(ValueError):
    """Bytes that are not what a depth member's extension says (decode.DecodeError subclasses it)."""


def encode_depth(depth: np.ndarray, codec: str) -> tuple[str, bytes]:
    """(H, W) uint16 -> (member extension, bytes)."""
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"depth must be 2-D uint16, got {depth.dtype} {depth.shape}")
    if codec == "png":
        import cv2

        ok, png = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        assert ok
        return MEMBERS["png"], png.tobytes()
    if codec == "zstd":
        import zstandard

        f = io.BytesIO()
        np.save(f, np.ascontiguousarray(depth), allow_pickle=False)
        # with its content checksum (xxhash, 4 bytes): a flipped byte is an error, never other depth
        return MEMBERS["zstd"], zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_checksum=True).compress(f.getvalue())
    raise ValueError(f"depth codec must be one of {', '.join(CODECS)}, got {codec!r}")


_HEADERS: dict[bytes, tuple[np.dtype, tuple[int, ...], int]] = {}  # a build's frames share one .npy header


def _npy(data: bytes) -> np.ndarray:
    """A .npy's array without pickle, fast for a header seen before (np.load parses it anew each time)."""
    end = 10 + int.from_bytes(data[8:10], "little") if data[:8] == b"\x93NUMPY\x01\x00" else -1
    known = _HEADERS.get(data[:end]) if end > 0 else None
    if known is None:
        try:
            a = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, EOFError, OSError) as e:
            raise DepthCodecError(f"invalid npy inside: {e}") from None
        if end > 0 and len(_HEADERS) < 64 and a.dtype != object:
            _HEADERS[data[:end]] = (a.dtype, a.shape, end)
        return a
    dtype, shape, offset = known
    if len(data) - offset != dtype.itemsize * int(np.prod(shape)):
        raise DepthCodecError(f"invalid npy inside: {len(data) - offset} bytes of data for {dtype} {shape}")
    return np.frombuffer(data, dtype, offset=offset).reshape(shape).copy()  # writable, as a PNG decode is


def decode_zstd_npy(data: bytes) -> np.ndarray:
    """A `.npy.zst` member -> its array (read-only view of the decompressed bytes)."""
    import zstandard

    try:
        params = zstandard.get_frame_parameters(data)
        size = params.content_size
        if size == zstandard.CONTENTSIZE_UNKNOWN or size > MAX_DECODED_BYTES:
            raise DepthCodecError(f"zstd frame of {'unknown' if size == zstandard.CONTENTSIZE_UNKNOWN else size} "
                                  f"decoded bytes (at most {MAX_DECODED_BYTES} are read)")
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=MAX_DECODED_BYTES)
    except zstandard.ZstdError as e:
        raise DepthCodecError(f"undecodable zstd ({len(data)} bytes): {e}") from None
    if len(raw) != size:
        raise DepthCodecError(f"zstd frame gave {len(raw)} bytes, its header says {size} (truncated?)")
    return _npy(raw)


def depth_member(members: dict) -> str:
    """The extension of a sample's depth member (a build holds one coding), or KeyError."""
    for ext in DEPTH_MEMBERS:
        if ext in members:
            return ext
    raise KeyError("depth")
