"""Finding the scans of a ScanNet source folder and opening each with the right reader.

Accepted layouts: ScanNet's download (`SOURCE/scans/<scene>/<scene>.sens`, plus `SOURCE/scans_test/`),
the same with scene folders exported by ScanNet's reader (color/, depth/, pose/, intrinsic/), or a
folder that directly holds scene folders. SOURCE may be a URL (s3://bucket/scannet, ...: see dpr_data.storage).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..errors import SourceError
from ..storage import as_path, storage_errors
from .exported import ExportedScanReader, is_exported_scan
from .sens import SensReader

SCAN_FOLDERS = ("scans", "scans_test")


@dataclass(frozen=True)
class SceneSource:
    scene_id: str
    path: Path  # the .sens file, or the exported scene folder (a UPath when the source is a URL)
    kind: Literal["sens", "exported", "missing"]


def _scene_source(d: Path) -> SceneSource:
    sens = d / f"{d.name}.sens"
    if sens.is_file():
        return SceneSource(d.name, sens, "sens")
    if is_exported_scan(d):
        return SceneSource(d.name, d, "exported")
    return SceneSource(d.name, sens, "missing")


def find_scenes(root: str | os.PathLike) -> list[SceneSource]:
    """Every scene folder under the source, sorted by scene id."""
    root = as_path(root, SourceError)
    with storage_errors(str(root), SourceError, "cannot list"):
        if not root.is_dir():
            raise SourceError(f"{root}: source folder does not exist")
        parents = [root / s for s in SCAN_FOLDERS if (root / s).is_dir()] or [root]
        scenes = {}
        for parent in parents:
            for d in sorted(parent.iterdir(), key=lambda p: p.name):
                if d.name.startswith("scene") and d.is_dir():
                    scenes.setdefault(d.name, _scene_source(d))
    if not scenes:
        raise SourceError(f"{root}: no scene folders (expected {root}/scans/<scene_id>/<scene_id>.sens)")
    return [scenes[k] for k in sorted(scenes)]


def open_scan(src: SceneSource) -> SensReader | ExportedScanReader:
    if src.kind == "sens":
        return SensReader(src.path)
    if src.kind == "exported":
        return ExportedScanReader(src.path)
    raise SourceError(f"{src.path}: missing (and {src.path.parent} is no exported scan: no color/ and intrinsic/)")
