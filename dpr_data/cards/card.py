"""`dpr-data card PATH`: write PATH/README.md, a Hugging Face dataset card, and the sample grid it shows.

The front matter is a DatasetCardData (metadata.py); the body is templates/dataset_card.md rendered by
DatasetCard.from_template with the numbers of describe.py. Rerunning on an unchanged build writes the same
bytes, from any working directory (paths are shown as the manifest records them).
"""

from __future__ import annotations

import json
import os
from importlib import metadata as importlib_metadata
from importlib import resources
from pathlib import Path

from huggingface_hub import DatasetCard

from ..errors import CardError, DprDataError
from ..shards.inspect import human_size
from ..shards.manifest import Manifest, read_manifest, state_only
from ..shards.preview import write_preview
from .describe import (
    SCANNET_KIND,
    demos_stats,
    display_path,
    equivalent_command,
    file_checksums,
    sample_features,
    scannet_stats,
    seeds,
    shard_table,
    split_table,
)
from .metadata import card_data

CARD_NAME = "README.md"
PREVIEW_NAME = "samples.png"
TEMPLATE = "dataset_card.md"


def _vec(xs: list[float]) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in xs) + "]"


def tool_version() -> str:
    try:
        return importlib_metadata.version("dpr")
    except importlib_metadata.PackageNotFoundError:  # running from a tree that is not installed
        from .. import __version__

        return __version__


def _wds_urls(split: dict) -> str:
    pattern = split["patterns"][0]
    n = split["num_shards"]
    return pattern.replace("*", "000000") if n == 1 else pattern.replace("*", f"{{000000..{n - 1:06d}}}")




def template_context(out: Path, m: Manifest, features, sample_key: str | None, preview: str) -> dict:
    """Everything the template shows (plain data; also what the tests compare against)."""
    extra = m.model_extra or {}
    splits = split_table(m)
    ctx = {
        "kind": m.kind, "format": m.format, "format_version": m.format_version, "complete": m.complete,
        "tool_version": m.tool_version, "card_tool_version": tool_version(),
        "source": extra.get("source") or display_path(m.config.get("source", "?")),
        "command": equivalent_command(m, out), "seeds": seeds(m),
        "config_json": json.dumps({k: display_path(v) if isinstance(v, str) and os.path.isabs(v) else v
                                   for k, v in m.config.items()}, indent=1, sort_keys=True),
        "splits": splits, "shards": shard_table(m), "files": file_checksums(out),
        "features": features, "sample_key": sample_key, "wds_urls": _wds_urls(splits[0]),
        "preview": None if state_only(m) else preview, "size": human_size, "vec": _vec,
    }
    if m.kind == SCANNET_KIND:
        ctx["scannet"] = scannet_stats(out, m)
        ctx["source"] = f"ScanNet-layout scans in `{display_path(m.config.get('source', '?'))}`"
        ctx["preview_caption"] = "Each row: one frame's RGB beside its depth (turbo colour map, 0.3-5 m; black = invalid)."
    else:
        ctx["demos"] = demos_stats(out, m)
        ctx["preview_caption"] = "Each row: one step, its camera views side by side."
    return ctx


def build_card(out: str | os.PathLike, preview: str = PREVIEW_NAME, pretty_name: str | None = None,
               manifest: Manifest | None = None) -> DatasetCard:
    """The card of the build in OUT (nothing is written). `preview` is the sample grid's path as the card
    links it (relative to the card); `manifest`: OUT's, where the caller has read it already."""
    out = Path(out)
    try:
        m = manifest if manifest is not None else read_manifest(out)
        key, features = sample_features(out, m)
        data = card_data(m, features, pretty_name)
        ctx = template_context(out, m, features, key, preview)
    except DprDataError as e:
        raise CardError(f"{out}: cannot describe the build: {e}") from None
    template = resources.files(__package__).joinpath("templates", TEMPLATE).read_text(encoding="utf-8")
    return DatasetCard.from_template(data, template_str=template, **ctx)


def write_card(out: str | os.PathLike, dest: str | os.PathLike | None = None, samples: int = 4,
               pretty_name: str | None = None) -> Path:
    """Write DEST/README.md (DEST defaults to OUT) and DEST/samples.png (`samples` rows); returns the card path.

    Both are written to temporary names first and renamed, so a failed run leaves the old card in place."""
    out = Path(out)
    dest = Path(dest) if dest is not None else out
    if not out.is_dir():
        raise CardError(f"{out}: not a folder")
    try:
        m = read_manifest(out)
    except DprDataError as e:
        raise CardError(f"{out}: cannot describe the build: {e}") from None
    card = build_card(out, PREVIEW_NAME, pretty_name, m)
    dest.mkdir(parents=True, exist_ok=True)
    tmp_png = dest / f".{PREVIEW_NAME}.tmp.png"  # cv2 picks the encoder by the suffix
    grid = not state_only(m)
    if grid:
        try:
            write_preview(out, tmp_png, samples=samples)
        except DprDataError as e:
            tmp_png.unlink(missing_ok=True)
            raise CardError(f"{out}: cannot draw the sample grid: {e}") from None
    tmp_md = dest / f".{CARD_NAME}.tmp"
    card.save(tmp_md)
    if grid:
        os.replace(tmp_png, dest / PREVIEW_NAME)
    else:  # a state-only build: no grid, and none left over from an earlier card
        (dest / PREVIEW_NAME).unlink(missing_ok=True)
    os.replace(tmp_md, dest / CARD_NAME)
    return dest / CARD_NAME
