"""The only decoders used on shard members: by extension, no pickle, 16-bit depth kept as uint16.

webdataset's default handlers unpickle `.pyd`/`.pickle` members and turn 16-bit PNGs into 8-bit images;
these do neither. Unknown extensions are refused rather than guessed.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from typing import Any

import cv2
import numpy as np
import simplejpeg

from ..quiet import c_stderr
from .depth_codec import DepthCodecError, decode_zstd_npy, depth_member


class DecodeError(DepthCodecError):
    """A member's bytes are not what its extension says."""


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_problem(data: bytes) -> str | None:
    """What is wrong with a PNG's chunk structure (signature, lengths, CRCs, IEND), or None. Checked before
    libpng sees the bytes: libpng prints its own complaints to stderr ("libpng error: ...") on damaged data, and
    every damage by flipped or lost bytes breaks a chunk's CRC or framing first."""
    if not data.startswith(PNG_SIGNATURE):
        return "no PNG signature"
    pos, n, view = len(PNG_SIGNATURE), len(data), memoryview(data)
    while pos + 12 <= n:
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > n:
            return f"chunk {kind.decode('latin-1')!r} at byte {pos} claims {length} bytes, {n - pos - 12} remain (truncated?)"
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(view[pos + 4:end - 4]) != crc:
            return f"chunk {kind.decode('latin-1')!r} at byte {pos} fails its CRC"
        if kind == b"IEND":
            return None
        pos = end
    return "no IEND chunk (truncated?)"


def frame_members(members: dict) -> str:
    """Check a build-scannet sample has its jpg, one depth member and its json; the depth member's extension."""
    for m in ("jpg", "json"):
        if m not in members:
            raise DecodeError(f"missing member .{m}")
    try:
        return depth_member(members)
    except KeyError:
        raise DecodeError("missing member .depth.png (or .depth.npy.zst)") from None


JPEG_REDUCTIONS = (1, 2, 4, 8)


def decode_jpeg(data: bytes, reduce: int = 1, ext: str = "jpg", size: tuple[int, int] | None = None) -> np.ndarray:
    """A JPEG -> (ceil(H / reduce), ceil(W / reduce), 3) uint8 RGB, by libjpeg-turbo (simplejpeg), strictly: data
    that libjpeg only warns about (truncated, corrupt entropy-coded segments) is a DecodeError too. `reduce` in
    JPEG_REDUCTIONS decodes in the DCT domain at that fraction of the size (scaled IDCT: output pixel i is the
    mean-like filter of source pixels [reduce i, reduce (i + 1))), several times cheaper than decoding in full
    and resizing. EXIF orientation is not applied and CMYK JPEGs are refused (OpenCV did both): the builders
    write plain RGB JPEGs. `size`: the (H, W) the full-size image must have (the frame's depth), else a DecodeError."""
    if reduce not in JPEG_REDUCTIONS:  # a caller's bug, not damaged data (which the loaders skip)
        raise RuntimeError(f"reduce must be one of {JPEG_REDUCTIONS}, got {reduce}")
    try:
        if reduce == 1:
            img = simplejpeg.decode_jpeg(data, "RGB")
            h, w = img.shape[:2]
        else:
            h, w = simplejpeg.decode_jpeg_header(data)[:2]
            img = simplejpeg.decode_jpeg(data, "RGB", min_height=-(-h // reduce), min_width=-(-w // reduce))
    except ValueError as e:
        raise DecodeError(f"undecodable {ext} ({len(data)} bytes): {e}") from None
    if size is not None and (h, w) != tuple(size):
        raise DecodeError(f"depth {tuple(size)} and rgb {(h, w)} differ in size")
    if img.shape[:2] != (-(-h // reduce), -(-w // reduce)):  # libjpeg-turbo scales by eighths: 1/2, 1/4, 1/8 exist
        raise DecodeError(f"{ext}: a 1/{reduce} decode of {w}x{h} gave {img.shape[1]}x{img.shape[0]}")
    return img


def decode_member(ext: str, data: bytes) -> Any:
    """Decode one member: jpg -> (H,W,3) uint8 RGB; *depth.png and *depth.npy.zst -> (H,W) uint16; png -> uint8
    RGB or gray; json -> object; npy (and npy.zst) -> array (allow_pickle=False); txt -> str."""
    kind = ext.rsplit(".", 1)[-1]  # "proprio.npy" is an npy, "base_camera.depth.png" a png
    if ext.endswith("npy.zst"):  # depth_codec "zstd": a .npy compressed by zstd
        try:
            a = decode_zstd_npy(data)
        except DepthCodecError as e:
            raise DecodeError(f"{ext}: {e}") from None
        if ext.endswith("depth.npy.zst") and (a.dtype != np.uint16 or a.ndim != 2):
            raise DecodeError(f"{ext} is {a.dtype} with shape {a.shape}, expected 2-D uint16")
        return a
    if kind == "json":
        try:
            return json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DecodeError(f"invalid json: {e}") from None
    if kind == "txt":
        return data.decode("utf-8")
    if kind == "npy":
        try:
            return np.load(io.BytesIO(data), allow_pickle=False)
        except ValueError as e:
            raise DecodeError(f"invalid npy: {e}") from None
    if kind in ("jpg", "jpeg"):
        return decode_jpeg(data, ext=ext)
    if kind == "png":
        if (problem := png_problem(data)) is not None:
            raise DecodeError(f"undecodable {ext} ({len(data)} bytes): {problem}")
        with c_stderr() as printed:  # the chunks were checked above; zlib damage inside them is still printed
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or printed():
            raise DecodeError(f"undecodable {ext} ({len(data)} bytes)" + (f": {printed()}" if printed() else ""))
        if ext.endswith("depth.png"):
            if img.dtype != np.uint16 or img.ndim != 2:
                raise DecodeError(f"depth.png is {img.dtype} with shape {img.shape}, expected 2-D uint16")
            return img
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
        return img
    raise DecodeError(f"unknown member type '.{ext}'")
