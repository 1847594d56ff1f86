"""Streaming reader of ScanNet `.sens` files, format version 4.

Layout (little-endian), as written by ScanNet's `SensorData::saveToFile`:

    uint32 version (4) | uint64 n | char sensor_name[n]
    float32 intrinsic_color[4][4], extrinsic_color[4][4], intrinsic_depth[4][4], extrinsic_depth[4][4]
    int32 color_compression (0 raw, 1 png, 2 jpeg) | int32 depth_compression (0 raw_ushort, 1 zlib_ushort, 2 occi)
    uint32 color_width, color_height, depth_width, depth_height | float32 depth_shift | uint64 num_frames
    num_frames x { float32 camera_to_world[4][4] | uint64 timestamp_color, timestamp_depth
                   | uint64 color_size, depth_size | color bytes | depth bytes }
    uint64 num_imu | num_imu x 128-byte IMU records (not frames; never read here)

Unlike ScanNet's own reader, which loads the whole scan (1-3 GB) into memory, this one hops from frame
header to frame header (96 bytes each) and reads a frame's payload only when asked, so memory stays flat
and frames skipped by a frame-skip are never read.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from ..errors import SourceError, UnsupportedFormatError
from ..quiet import c_stderr
from ..storage import as_path, is_url, open_ranged, storage_errors

SENS_VERSION = 4
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_FRAME_HEADER = struct.Struct("<16f4Q")  # camera_to_world, ts_color, ts_depth, color_size, depth_size
_TAIL = struct.Struct("<iiIIIIfQ")


@dataclass(frozen=True)
class SensHeader:
    """What a .sens file says about its cameras. Intrinsics are 3x3 float64 in pixels at each stream's size."""

    version: int
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray  # 4x4 float64, colour camera to sensor
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray  # 4x4 float64, depth camera to sensor
    color_compression: str
    depth_compression: str
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float  # raw depth units per metre (1000: millimetres)
    num_frames: int
    frames_offset: int  # byte offset of the first frame record


@dataclass(frozen=True)
class FrameEntry:
    """One frame record's header: where its payloads lie, and its pose."""

    index: int
    camera_to_world: np.ndarray  # 4x4 float32, camera (x right, y down, z forward) to world, metres
    timestamp_color: int | None  # microseconds, as the sensor wrote them (None: not recorded)
    timestamp_depth: int | None
    color_offset: int
    color_size: int
    depth_size: int


@dataclass(frozen=True)
class RawFrame:
    """A frame's undecoded payloads."""

    entry: FrameEntry
    color_bytes: bytes
    depth_bytes: bytes


def _read_exact(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise SourceError(f"{path}: truncated: file ends inside {what} (wanted {n} bytes, got {len(data)})")
    return data


def read_header(f: BinaryIO, path: Path, file_size: int) -> SensHeader:
    """Read and check the header at the start of an open .sens file of `file_size` bytes."""
    (version,) = struct.unpack("<I", _read_exact(f, 4, path, "the header"))
    if version != SENS_VERSION:
        raise UnsupportedFormatError(f"{path}: .sens format version {version}, expected {SENS_VERSION}")
    (name_len,) = struct.unpack("<Q", _read_exact(f, 8, path, "the header"))
    if name_len > 4096:
        raise SourceError(f"{path}: corrupt header: sensor name length {name_len}")
    name = _read_exact(f, name_len, path, "the header").decode("utf-8", errors="replace")
    mats = np.frombuffer(_read_exact(f, 256, path, "the header"), dtype="<f4").reshape(4, 4, 4)
    cc, dc, cw, ch, dw, dh, shift, n = _TAIL.unpack(_read_exact(f, _TAIL.size, path, "the header"))
    if cc not in COLOR_COMPRESSION or dc not in DEPTH_COMPRESSION:
        raise SourceError(f"{path}: corrupt header: compression types colour={cc} depth={dc}")
    if not (0 < cw <= 16384 and 0 < ch <= 16384 and 0 < dw <= 16384 and 0 < dh <= 16384):
        raise SourceError(f"{path}: corrupt header: image sizes colour {cw}x{ch}, depth {dw}x{dh}")
    if not (np.isfinite(shift) and shift > 0):
        raise SourceError(f"{path}: corrupt header: depth_shift {shift}")
    rest = file_size - f.tell()
    if n > rest // _FRAME_HEADER.size:
        raise SourceError(f"{path}: truncated, or its frame count is damaged: the header claims {n} frames, the "
                          f"{rest} bytes after it hold at most {rest // _FRAME_HEADER.size} frame records")
    return SensHeader(
        version=version,
        sensor_name=name,
        intrinsic_color=mats[0, :3, :3].astype(np.float64),
        extrinsic_color=mats[1].astype(np.float64),
        intrinsic_depth=mats[2, :3, :3].astype(np.float64),
        extrinsic_depth=mats[3].astype(np.float64),
        color_compression=COLOR_COMPRESSION[cc],
        depth_compression=DEPTH_COMPRESSION[dc],
        color_width=cw,
        color_height=ch,
        depth_width=dw,
        depth_height=dh,
        depth_shift=float(shift),
        num_frames=n,
        frames_offset=f.tell(),
    )


class SensReader:
    """Reads one .sens file lazily. Use as a context manager; `frames()` walks frame headers only."""

    def __init__(self, path):
        """`path`: a local path or a URL (see dpr_data.storage); on a store, only the headers and the payloads
        read are fetched, by range."""
        self.path = as_path(path, SourceError)
        with storage_errors(str(self.path), SourceError, "cannot open"):
            try:
                self.file_size = self.path.stat().st_size
                self._f: BinaryIO = open_ranged(self.path, self.file_size)
            except OSError as e:
                if is_url(self.path):
                    raise
                raise SourceError(f"{self.path}: cannot open: {e.strerror}") from None
        with storage_errors(str(self.path), SourceError, "cannot read"):
            self.header = read_header(self._f, self.path, self.file_size)
        self._index: list[FrameEntry] | None = None

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> SensReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def index(self, frame_skip: int = 1) -> list[FrameEntry]:
        """Headers of frames 0, skip, 2*skip, ...; found by seeking from header to header (no payload is read).

        Every header is walked, so a record that runs past the end of the file raises SourceError naming
        the frame before anything is decoded.
        """
        if self._index is None:
            with storage_errors(str(self.path), SourceError, "cannot read"):
                self._index = self._walk()
        return self._index[::frame_skip]

    def _walk(self) -> list[FrameEntry]:
        entries = []
        pos = self.header.frames_offset
        h = self.header  # twice the raw size (and 64 KiB of headers): no codec's output is larger
        max_color = 2 * h.color_width * h.color_height * 3 + 65536
        max_depth = 2 * h.depth_width * h.depth_height * 2 + 65536
        for i in range(self.header.num_frames):
            self._f.seek(pos)
            raw = self._f.read(_FRAME_HEADER.size)
            if len(raw) != _FRAME_HEADER.size:
                raise SourceError(
                    f"{self.path}: truncated at frame {i}: the header claims {self.header.num_frames} frames, "
                    f"the file ends after {i} (a truncated file or a damaged frame count)"
                )
            vals = _FRAME_HEADER.unpack(raw)
            ts_c, ts_d, c_size, d_size = vals[16:]
            start = pos + _FRAME_HEADER.size
            left = self.file_size - start
            if c_size > max_color or d_size > max_depth:
                raise SourceError(
                    f"{self.path}: corrupt frame header {i}: it claims a {c_size}-byte colour and a {d_size}-byte "
                    f"depth payload, more than any encoding of a {h.color_width}x{h.color_height} frame "
                    f"({max_color}) and a {h.depth_width}x{h.depth_height} depth ({max_depth}) takes"
                )
            if c_size + d_size > left:
                raise SourceError(
                    f"{self.path}: truncated at frame {i}: its payload ({c_size}+{d_size} bytes) runs past the "
                    f"end of the file ({left} bytes left)"
                )
            pose = np.array(vals[:16], dtype=np.float32).reshape(4, 4)
            entries.append(FrameEntry(i, pose, ts_c, ts_d, start, c_size, d_size))
            pos = start + c_size + d_size
        return entries

    def read(self, entry: FrameEntry) -> RawFrame:
        """Read one frame's payloads (one seek, one read)."""
        n = entry.color_size + entry.depth_size
        with storage_errors(str(self.path), SourceError, f"cannot read frame {entry.index}"):
            self._f.seek(entry.color_offset)
            data = self._f.read(n)
        if len(data) != n:
            raise SourceError(f"{self.path}: truncated at frame {entry.index}: payload cut short")
        return RawFrame(entry, data[: entry.color_size], data[entry.color_size :])


class DamagedFrame(SourceError):
    """A payload that decodes, but that its codec reports as damaged: its frame is dropped and counted."""


def decode_color(
    data: bytes, compression: str, width: int, height: int, reduce: int = 1, where: str = ""
) -> np.ndarray:
    """Decode a colour payload to (H/reduce, W/reduce, 3) uint8 **BGR** (OpenCV's order).

    `reduce` in {1, 2, 4, 8} decodes a JPEG at that fraction of its size in the DCT domain (libjpeg's
    scaled decoding: much faster than decoding in full and resizing); other formats are area-resized.
    The output pixel i covers source pixels [reduce*i, reduce*(i+1)).
    """
    if compression == "jpeg":
        flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
        with c_stderr() as printed:  # libjpeg reports damage by printing it
            img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if img is None:
            why = f": {printed()}" if printed() else ""
            raise SourceError(f"{where}: undecodable JPEG colour ({len(data)} bytes){why}")
        if printed():  # decoded, but libjpeg found the data damaged: the frame is dropped, not the scene
            raise DamagedFrame(f"{where}: damaged JPEG colour ({printed()})")
        expect = (-(-height // reduce), -(-width // reduce))
        if img.shape[:2] != expect:
            raise SourceError(f"{where}: colour is {img.shape[1]}x{img.shape[0]} reduced, expected "
                              f"{expect[1]}x{expect[0]}")
        return img
    if compression == "raw":
        if len(data) != width * height * 3:
            raise SourceError(f"{where}: raw colour has {len(data)} bytes, expected {width * height * 3}")
        img = np.frombuffer(data, np.uint8).reshape(height, width, 3)[:, :, ::-1]
    elif compression == "png":
        with c_stderr() as printed:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None or printed() or img.shape[:2] != (height, width):
            raise SourceError(f"{where}: undecodable PNG colour ({len(data)} bytes)")
    else:
        raise UnsupportedFormatError(f"{where}: colour compression '{compression}' is not supported")
    if reduce > 1:
        size = (-(-width // reduce), -(-height // reduce))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


def decode_depth(data: bytes, compression: str, width: int, height: int, where: str = "") -> np.ndarray:
    """Decode a depth payload to (H, W) uint16 in the file's raw units (metres = raw / depth_shift; 0 = invalid)."""
    if compression == "png_ushort":  # exported scans
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.shape != (height, width):
            raise SourceError(f"{where}: depth is not a {width}x{height} uint16 PNG")
        return img
    if compression == "zlib_ushort":
        try:
            data = zlib.decompress(data)
        except zlib.error as e:
            raise SourceError(f"{where}: undecodable zlib depth: {e}") from None
    elif compression == "occi_ushort":
        raise UnsupportedFormatError(f"{where}: depth compression 'occi_ushort' is not supported "
                                     f"(ScanNet's public scans use zlib_ushort)")
    elif compression != "raw_ushort":
        raise UnsupportedFormatError(f"{where}: depth compression '{compression}' is not supported")
    if len(data) != width * height * 2:
        raise SourceError(f"{where}: depth has {len(data)} bytes, expected {width * height * 2}")
    return np.frombuffer(data, dtype="<u2").reshape(height, width)
