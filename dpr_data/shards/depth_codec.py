"""The lossless codings of 16-bit depth members, chosen at build time (`build-scannet --depth-codec`).

- `png` (the default): `depth.png`, a 16-bit grey PNG (zlib level 1). Every image tool reads it; the Hugging Face
  viewer shows it.
- `zstd`: `depth.npy.zst`, a NumPy .npy file (its header names dtype and shape) compressed by Zstandard (level 3,
  with zstd's content checksum, as a PNG has its CRCs).
  Measured by pipelines/benchmarks/bench_depth_codecs.py on 320x240 frames, one core: 0.65x the PNG's bytes on depth with
  sensor-like noise and 0.80x on the smooth sample, decoded 4-8x faster. Reading it anywhere takes numpy and a
  zstd decoder (python-zstandard; Python 3.14's compression.zstd):

      np.load(io.BytesIO(zstandard.decompress(sample["depth.npy.zst"])))

Both hold the same uint16 values, bit for bit (tested).
"""

from __future__ import annotations

import io
import math
import threading

import numpy as np

CODECS = ("png", "zstd")
MEMBERS = {"png": "depth.png", "zstd": "depth.npy.zst"}
DEPTH_MEMBERS = tuple(MEMBERS.values())
PNG_COMPRESSION = 1  # zlib level of the depth PNG: 1 is ~3x faster to write than 3, ~8% larger
ZSTD_LEVEL = 3
MAX_DECODED_BYTES = 256 * 2**20  # a frame claiming more than this is damaged (or hostile), not decoded


_LOCAL = threading.local()  # one zstd decompression context per thread, reused: a fresh one costs more than a frame


def _decompressor():
    d = getattr(_LOCAL, "zstd", None)
    if d is None:
        import zstandard

        d = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return d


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


_HEADERS: dict[bytes, tuple[np.dtype, tuple[int, ...], bool, int]] = {}  # a build's frames share one header


def _header(data: bytes) -> tuple[np.dtype, tuple[int, ...], bool, int]:
    """A .npy's (dtype, shape, fortran_order, data offset), read by numpy's own header parser; nothing is
    allocated from it here."""
    f = io.BytesIO(data)
    try:
        major, _ = np.lib.format.read_magic(f)
        if major not in (1, 2):
            raise ValueError(f"npy format version {major} is not read")
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
    except (ValueError, EOFError, SyntaxError) as e:
        raise DepthCodecError("invalid npy inside: " + " ".join(str(e).split())[:200]) from None
    if dtype.hasobject:
        raise DepthCodecError(f"invalid npy inside: dtype {dtype} holds Python objects (never unpickled)")
    return dtype, tuple(shape), bool(fortran), f.tell()


def _npy(data: bytes) -> np.ndarray:
    """A .npy's array, without pickle: its header parsed (once per distinct header), its length checked
    against the header before anything is allocated, the data copied out (writable, as a PNG decode is)."""
    end = 10 + int.from_bytes(data[8:10], "little") if data[:8] == b"\x93NUMPY\x01\x00" else -1
    known = _HEADERS.get(data[:end]) if end > 10 else None
    if known is None:
        known = _header(data)
        if end > 10 and known[3] == end and len(_HEADERS) < 64:
            _HEADERS[data[:end]] = known
    dtype, shape, fortran, offset = known
    want = dtype.itemsize * math.prod(shape)  # exact: no overflow for a header claiming absurd sizes
    if len(data) - offset != want:
        raise DepthCodecError(f"invalid npy inside: {len(data) - offset} bytes of data, its header says {want} "
                              f"({dtype} {shape})")
    a = np.frombuffer(data, dtype, offset=offset)
    return a.reshape(shape, order="F" if fortran else "C").copy(order="C")


def decode_zstd_npy(data: bytes) -> np.ndarray:
    """A `.npy.zst` member -> its array: one zstd frame with its content size and checksum (as encode_depth
    writes it; the checksum is verified), nothing after it, then the .npy (see _npy)."""
    import zstandard

    try:
        params = zstandard.get_frame_parameters(data)
        size = params.content_size
        if size == zstandard.CONTENTSIZE_UNKNOWN or size > MAX_DECODED_BYTES:
            raise DepthCodecError(f"zstd frame of {'unknown' if size == zstandard.CONTENTSIZE_UNKNOWN else size} "
                                  f"decoded bytes (at most {MAX_DECODED_BYTES} are read)")
        if not params.has_checksum:
            raise DepthCodecError("zstd frame without its content checksum (encode_depth writes one)")
        d = _decompressor().decompressobj()
        raw = d.decompress(data)
        if not d.eof or d.unused_data:
            raise DepthCodecError("zstd frame " + ("cut short (truncated?)" if not d.eof else
                                                   f"followed by {len(d.unused_data)} more bytes"))
    except zstandard.ZstdError as e:
        raise DepthCodecError(f"undecodable zstd ({len(data)} bytes): " + " ".join(str(e).split())) from None
    if len(raw) != size:
        raise DepthCodecError(f"zstd frame gave {len(raw)} bytes, its header says {size} (truncated?)")
    return _npy(raw)


def depth_member(members: dict) -> str:
    """The extension of a sample's depth member (a build holds one coding), or KeyError."""
    for ext in DEPTH_MEMBERS:
        if ext in members:
            return ext
    raise KeyError("depth")
