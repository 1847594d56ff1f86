"""`dpr-data card PATH --check`: a card's numbers against the manifest, its enum fields against the Hub's values.

The front matter and the split and checksum tables are checked against the manifest itself (not against a
freshly rendered card), so a bug in the card writer is caught too: split counts and bytes (front matter and
body), data_files patterns, shard checksums, the sha256 of manifest/index/stats, the size category, the licence
and gating of ScanNet-derived data, the feature names, and that every image the card shows exists. Then the rest
of the body is compared with the card the build gives now, line by line: every line of it that states a number or
lies in a code block (the rebuild command, the config, frames written, drop counts, depth and action statistics,
scene counts, ...) must be in the card unchanged; prose a user added is left alone. Each problem is one line
naming the card and the field or line.
"""

from __future__ import annotations

import difflib
import fnmatch
import os
import re
from pathlib import Path

import yaml
from huggingface_hub import DatasetCard

from ..shards.manifest import read_manifest
from .card import CARD_NAME
from .describe import SCANNET_KIND, file_checksums, sample_features, split_table
from .hub_values import ENUM_FIELDS, invalid_enum_values, size_category
from .metadata import KIND_METADATA

REQUIRED = ("license", "task_categories", "size_categories", "tags", "configs", "dataset_info")
_ROW = re.compile(r"^\|(.*)\|\s*$")
IMAGE_REF = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")


def _section_rows(text: str, name: str) -> list[list[str]] | None:
    """The table rows between `<!-- dpr:NAME ... -->` and `<!-- /dpr:NAME -->`, cells stripped of ` and spaces."""
    match = re.search(rf"<!-- dpr:{name}\b.*?-->(.*?)<!-- /dpr:{name} -->", text, re.S)
    if match is None:
        return None
    rows = []
    for line in match.group(1).splitlines():
        if (r := _ROW.match(line.strip())) is None:
            continue
        cells = [c.strip().strip("`") for c in r.group(1).split("|")]
        if cells[0] in ("split", "shard") or set(cells[0]) <= set("-:"):
            continue  # the header and its rule
        rows.append(cells)
    return rows


def _int(s: str) -> int | str:
    try:
        return int(s.replace(",", ""))
    except ValueError:
        return s


def check_card(out: str | os.PathLike, card_path: str | os.PathLike | None = None) -> list[str]:
    """Problems of OUT's card (OUT/README.md unless `card_path`), one line each; empty when it is right.
    Raises ShardError when OUT's manifest itself cannot be read."""
    out = Path(out)
    path = Path(card_path) if card_path is not None else out / CARD_NAME
    m = read_manifest(out)
    if not path.is_file():
        return [f"{path}: missing (write it with `dpr-data card {out}`)"]
    try:
        card = DatasetCard.load(path)
    except (ValueError, yaml.YAMLError, UnicodeDecodeError) as e:
        return [f"{path}: front matter does not parse: {str(e).splitlines()[0]}"]
    meta = card.data.to_dict()
    problems: list[str] = []

    def bad(field: str, card_value, expected, what: str = "manifest says") -> None:
        problems.append(f"{path}: {field}: card says {card_value!r}, {what} {expected!r}")

    # --- front matter: presence and the Hub's enums
    for field in REQUIRED:
        if field not in meta:
            problems.append(f"{path}: {field}: missing from the front matter")
    for field in (*ENUM_FIELDS, "source_datasets"):
        if field in meta:
            for v in invalid_enum_values(field, meta[field]):
                problems.append(f"{path}: {field}: {v!r} is not a value the Hub accepts (see dpr_data/cards/hub_values.py)")
    if meta.get("license") == "other" and not (meta.get("license_name") and meta.get("license_link")):
        problems.append(f"{path}: license_name/license_link: required when license is 'other'")
    expected = KIND_METADATA.get(m.kind, {})
    for field in ("license", "license_name", "license_link"):
        if field in expected and meta.get(field) != expected[field]:
            bad(field, meta.get(field), expected[field], f"a {m.kind!r} build requires")
    if m.kind == SCANNET_KIND and not meta.get("extra_gated_prompt"):
        problems.append(f"{path}: extra_gated_prompt: missing; ScanNet-derived data is gated, not for redistribution")

    # --- front matter: the numbers
    splits = {s["name"]: s for s in split_table(m)}
    total = sum(s["num_examples"] for s in splits.values())
    total_bytes = sum(s["num_bytes"] for s in splits.values())
    if meta.get("size_categories") not in ([size_category(total)], size_category(total)):
        bad("size_categories", meta.get("size_categories"), [size_category(total)])
    info = meta.get("dataset_info") or {}
    card_splits = {s.get("name"): s for s in info.get("splits", []) if isinstance(s, dict)}
    for name in sorted(set(splits) | set(card_splits)):
        have, want = card_splits.get(name), splits.get(name)
        if want is None:
            bad(f"dataset_info.splits[{name}]", "present", "no such split (or an empty one)")
        elif have is None:
            bad(f"dataset_info.splits[{name}]", "absent", f"{want['num_examples']} examples")
        else:
            for key in ("num_examples", "num_bytes"):
                if have.get(key) != want[key]:
                    bad(f"dataset_info.splits[{name}].{key}", have.get(key), want[key])
    for key in ("dataset_size", "download_size"):
        if info.get(key) != total_bytes:
            bad(f"dataset_info.{key}", info.get(key), total_bytes)
    _, features = sample_features(out, m)
    card_features = [f.get("name") for f in info.get("features", []) if isinstance(f, dict)]
    if sorted(card_features) != sorted(f.name for f in features):
        bad("dataset_info.features", sorted(card_features), sorted(f.name for f in features), "the first sample has")

    configs = meta.get("configs") or []
    default = next((c for c in configs if isinstance(c, dict) and c.get("config_name") == "default"), None)
    files = {d.get("split"): d.get("path") for d in (default or {}).get("data_files", []) if isinstance(d, dict)}
    all_shards = {s.path: name for name, rec in m.splits.items() for s in rec.shards}
    for name in sorted(set(splits) | set(files)):
        patterns = files.get(name)
        patterns = [patterns] if isinstance(patterns, str) else list(patterns or [])
        matched = {p for p in all_shards if any(fnmatch.fnmatchcase(p, pat) for pat in patterns)}
        want = {p for p, s in all_shards.items() if s == name}
        if matched != want:
            bad(f"configs.default.data_files[{name}]", patterns, f"{len(want)} shard(s) of split {name}, "
                f"patterns match {len(matched & want)} of them and {len(matched - want)} other(s)")

    # --- body: the tables the check knows by their markers
    shards = {s.path: {"num_samples": s.num_samples, "num_bytes": s.num_bytes, "sha256": s.sha256}
              for rec in m.splits.values() for s in rec.shards}
    for section, noun, want, cols in (
            ("splits", "split", splits, ("num_examples", "num_shards", "num_bytes")),
            ("checksums", "shard", shards, ("num_samples", "num_bytes", "sha256"))):
        rows = _section_rows(card.text, section)
        if rows is None:
            problems.append(f"{path}: body {section} table: missing (its <!-- dpr:{section} --> markers are gone)")
            continue
        body = {r[0]: r for r in rows}
        for name in sorted(set(want) | set(body)):
            r, w = body.get(name), want.get(name)
            if w is None or r is None:
                bad(f"body {section}[{name}]", "present" if r else "absent", "present" if w else f"no such {noun}")
                continue
            for col, key in enumerate(cols, start=1):
                cell = r[col] if len(r) > col else None
                value = cell if key == "sha256" or cell is None else _int(cell)
                if value != w[key]:
                    bad(f"body {section}[{name}].{key}", value, w[key])
    for f in file_checksums(out):
        if f"`{f['sha256']}`" not in card.text:
            problems.append(f"{path}: body checksums[{f['path']}]: its sha256 {f['sha256'][:12]}... is not in the card "
                            f"(the build changed since the card was written?)")
    for ref in IMAGE_REF.findall(card.text):
        if "://" not in ref and not (path.parent / ref).is_file():
            problems.append(f"{path}: image {ref}: missing next to the card")
    problems += _body_differences(out, card.text, path)
    return problems


def _same_command_elsewhere(want: str, have: str, out: Path) -> bool:
    """The rebuild command of a copy of the build (`dpr-data publish`): the same but for the output folder it names,
    which the manifest does not record."""
    import shlex

    if not want.startswith("dpr-data "):
        return False
    try:
        w, h = shlex.split(want), shlex.split(have)
    except ValueError:
        return False
    here = {out.as_posix(), out.parent.as_posix()}  # demos builds name OUT, the parent of OUT/<task>
    return len(w) == len(h) and all(a == b or a in here for a, b in zip(w, h))


_CARD_VERSION = re.compile(r"\(this card by `dpr` [^)]*\)")  # which dpr wrote the card is not the build's to know
MAX_LINES = 10


def _body_differences(out: Path, text: str, path: Path) -> list[str]:
    """Lines of the card the build gives now that state a number or sit in a code block, and that the card does
    not have unchanged (one problem per changed or removed line, at most MAX_LINES)."""
    from .card import build_card  # rendering imports the template machinery: only when checking

    refs = IMAGE_REF.findall(text)
    want = _CARD_VERSION.sub("(this card by `dpr` *)", build_card(out, refs[0] if refs else "samples.png").text)
    have = _CARD_VERSION.sub("(this card by `dpr` *)", text)
    want_lines, have_lines = want.splitlines(), have.splitlines()
    fenced, inside = set(), False
    for i, line in enumerate(want_lines):
        if line.startswith("```"):
            inside = not inside
        elif inside:
            fenced.add(i)
    problems = []
    matcher = difflib.SequenceMatcher(None, want_lines, have_lines, autojunk=False)
    for op, i1, i2, j1, j2 in matcher.get_opcodes():
        if op not in ("replace", "delete"):
            continue  # "insert": lines the user added
        for k, i in enumerate(range(i1, i2)):
            line = want_lines[i]
            if not (i in fenced or re.search(r"\d", line)):
                continue
            got = have_lines[j1 + k] if op == "replace" and j1 + k < j2 else None
            if got is not None and _same_command_elsewhere(line, got, out):
                continue
            where = f"line {j1 + k + 1}" if got is not None else f"after line {j1}"
            problems.append(f"{path}: body {where}: card says {got.strip() if got else '(nothing)'!r}, "
                            f"the build gives {line.strip()!r}")
    return problems[:MAX_LINES] + ([f"{path}: body: {len(problems) - MAX_LINES} more changed line(s)"]
                                   if len(problems) > MAX_LINES else [])
