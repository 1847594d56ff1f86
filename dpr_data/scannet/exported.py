"""Reader of scans already exported by ScanNet's reader (`SensorData.py`'s export_* functions):

    <scene>/color/N.jpg   <scene>/depth/N.png (uint16, raw sensor units)   <scene>/pose/N.txt (4x4)
    <scene>/intrinsic/intrinsic_color.txt, intrinsic_depth.txt (4x4), extrinsic_{color,depth}.txt (optional)

N is the original frame index (the exporter names files that way), so a frame-skip selects N % skip == 0.
The exporter records neither timestamps nor depth_shift: timestamps are None and depth_shift is ScanNet's
1000 (millimetres). It presents the same interface as `SensReader`, so the build treats both alike.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import SourceError
from ..storage import as_path, describe, is_url, storage_errors
from .sens import FrameEntry, RawFrame, SensHeader

EXPORTED_DEPTH_SHIFT = 1000.0


def _load_matrix(path: Path) -> np.ndarray:
    try:
        m = np.loadtxt(io.StringIO(path.read_text()), dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise SourceError(f"{path}: missing") from None
    except UnicodeDecodeError as e:
        raise SourceError(f"{path}: not a matrix of numbers: {e}") from None
    except ValueError as e:
        raise SourceError(f"{path}: not a matrix of numbers: {e}") from None
    if m.shape != (4, 4):
        raise SourceError(f"{path}: expected a 4x4 matrix, got shape {m.shape}")
    return m


def _image_size(path: Path, flags: int) -> tuple[int, int]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SourceError(f"{path}: missing") from None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise SourceError(f"{path}: cannot decode image")
    return img.shape[1], img.shape[0]


def is_exported_scan(scene_dir: Path) -> bool:
    return (scene_dir / "color").is_dir() and (scene_dir / "intrinsic").is_dir()


class ExportedScanReader:
    """Reads one exported scene folder lazily, with SensReader's interface (header, index, read)."""

    def __init__(self, scene_dir: str | os.PathLike):
        self.path = as_path(scene_dir, SourceError)
        with storage_errors(str(self.path), SourceError):
            self._open()

    def _open(self) -> None:
        color_dir = self.path / "color"
        try:
            names = [p.name for p in color_dir.iterdir()]
        except OSError as e:
            if is_url(color_dir):
                raise
            raise SourceError(f"{color_dir}: cannot list: {e.strerror}") from None
        indices = sorted(int(n[:-4]) for n in names if n.endswith(".jpg") and n[:-4].isdigit())
        if not indices:
            raise SourceError(f"{color_dir}: no N.jpg colour images")
        self._indices = indices
        intr = self.path / "intrinsic"
        ext_c = intr / "extrinsic_color.txt"
        ext_d = intr / "extrinsic_depth.txt"
        cw, ch = _image_size(color_dir / f"{indices[0]}.jpg", cv2.IMREAD_COLOR)
        dw, dh = _image_size(self._depth_path(indices[0]), cv2.IMREAD_UNCHANGED)
        self.header = SensHeader(
            version=0,
            sensor_name="exported",
            intrinsic_color=_load_matrix(intr / "intrinsic_color.txt")[:3, :3],
            extrinsic_color=_load_matrix(ext_c) if ext_c.exists() else np.eye(4),
            intrinsic_depth=_load_matrix(intr / "intrinsic_depth.txt")[:3, :3],
            extrinsic_depth=_load_matrix(ext_d) if ext_d.exists() else np.eye(4),
            color_compression="jpeg",
            depth_compression="png_ushort",
            color_width=cw,
            color_height=ch,
            depth_width=dw,
            depth_height=dh,
            depth_shift=EXPORTED_DEPTH_SHIFT,
            num_frames=indices[-1] + 1,
            frames_offset=0,
        )

    def _depth_path(self, i: int) -> Path:
        return self.path / "depth" / f"{i}.png"

    def close(self) -> None:
        pass

    def __enter__(self) -> ExportedScanReader:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def index(self, frame_skip: int = 1) -> list[FrameEntry]:
        with storage_errors(str(self.path), SourceError, "cannot read"):
            return self._index(frame_skip)

    def _index(self, frame_skip: int) -> list[FrameEntry]:
        entries = []
        for i in (i for i in self._indices if i % frame_skip == 0):
            pose = _load_matrix(self.path / "pose" / f"{i}.txt").astype(np.float32)
            entries.append(FrameEntry(i, pose, None, None, 0, 0, 0))
        return entries

    def read(self, entry: FrameEntry) -> RawFrame:
        paths = (self.path / "color" / f"{entry.index}.jpg", self._depth_path(entry.index))
        data = []
        for p in paths:
            try:
                data.append(p.read_bytes())
            except OSError as e:
                if is_url(p):
                    raise SourceError(f"{p}: cannot read: {describe(e)}") from None
                raise SourceError(f"{p}: cannot read: {e.strerror}") from None
        return RawFrame(entry, data[0], data[1])
