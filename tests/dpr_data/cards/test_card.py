"""Cards of real builds: they load with huggingface_hub, state the manifest's numbers, and --check catches edits."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
import yaml
from huggingface_hub import DatasetCard

from dpr_data.cards.card import write_card
from dpr_data.cards.check import check_card
from dpr_data.cards.hub_values import LICENSES, TASK_CATEGORIES, invalid_enum_values, size_category
from dpr_data.cli import main
from dpr_data.shards.manifest import read_manifest


def _front_matter(path) -> dict:
    text = path.read_text()
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n", 2)[1])


def test_card_loads_and_states_the_manifest(carded):
    m = read_manifest(carded)
    card = DatasetCard.load(carded / "README.md")
    meta = card.data.to_dict()
    assert meta == _front_matter(carded / "README.md")  # what the Hub parses is what we wrote
    assert meta["license"] in LICENSES and set(meta["task_categories"]) <= TASK_CATEGORIES
    nonempty = {k: r for k, r in m.splits.items() if r.num_samples}
    splits = {s["name"]: s for s in meta["dataset_info"]["splits"]}
    assert set(splits) == set(nonempty)
    for name, rec in nonempty.items():
        assert (splits[name]["num_examples"], splits[name]["num_bytes"]) == (rec.num_samples, rec.num_bytes)
        assert f"| {name} | {rec.num_samples} | {len(rec.shards)} | {rec.num_bytes} |" in card.text
        for s in rec.shards:
            assert f"| `{s.path}` | {s.num_samples} | {s.num_bytes} | `{s.sha256}` |" in card.text
    assert meta["size_categories"] == [size_category(sum(r.num_samples for r in nonempty.values()))]
    files = {d["split"]: d["path"] for d in meta["configs"][0]["data_files"]}
    assert set(files) == set(nonempty) and all(p.endswith("-*.tar") for p in files.values())
    names = {f["name"] for f in meta["dataset_info"]["features"]}
    grid = cv2.imread(str(carded / "samples.png"))
    assert "![A few samples](samples.png)" in card.text and grid is not None and grid.shape[0] > 0
    seed = "seed" if "seed" in m.config else "fraction_seed"
    assert f"Seeds: `{seed}={m.config[seed]}`" in card.text
    if m.kind == "scannet":
        assert names == {"jpg", "depth.png", "json"}
        assert grid.shape[1] == 2 * 320  # RGB beside depth at the stored 320x240
        assert meta["license_name"] == "scannet-terms-of-use" and meta["license_link"].endswith("ScanNet_TOS.pdf")
        assert "Not for redistribution" in meta["extra_gated_prompt"] and meta["extra_gated_fields"]
        assert "dpr-data build-scannet" in card.text and "--frame-skip 5" in card.text
        drops = sum(s.dropped.get("invalid_pose", 0) for s in m.scenes.values())
        assert f"| invalid_pose | {drops} |" in card.text
        assert "from dpr_data.loaders import pretrain_loader" in card.text
    else:
        assert names == {"base_camera.png", "hand_camera.png", "proprio.npy", "action.npy", "goal.npy", "json"}
        assert grid.shape[1] == 2 * 128  # both camera views
        assert meta["license"] == "apache-2.0" and "robotics" in meta["task_categories"]
        assert "dpr-data convert-demos" in card.text and "--seed 0" in card.text
        assert f"success rate {100 * m.model_extra['success_rate']:.1f}%" in card.text
        stats = json.loads((carded / "stats.json").read_text())
        assert f"| 0 | {stats['action']['mean'][0]:.4f} | {stats['action']['std'][0]:.4f} |" in card.text
        assert "from dpr_data.loaders import bc_loader" in card.text
    assert check_card(carded) == []


def test_card_is_reproducible(carded):
    """The same card again: its text byte for byte, its preview pixel for pixel (a PNG's bytes are the encoder's
    business: another zlib writes the same pixels otherwise)."""
    text, image = (carded / "README.md").read_bytes(), cv2.imread(str(carded / "samples.png"))
    write_card(carded)
    assert (carded / "README.md").read_bytes() == text
    assert image is not None and np.array_equal(cv2.imread(str(carded / "samples.png")), image)


def _check_cli(out, capsys) -> tuple[int, list[str]]:
    rc = main(["card", str(out), "--check"])
    err = capsys.readouterr().err.splitlines()
    return rc, [line for line in err if line.startswith("dpr-data: error:")]


EDITS = {
    "front matter count": (r"num_examples: (\d+)", lambda g: f"num_examples: {int(g) + 1}",
                           "dataset_info.splits[train].num_examples"),
    "invalid license": (r"license: (\S+)", lambda g: "license: scannet-tos-1.0", "license: 'scannet-tos-1.0'"),
    "body count": (r"\| train \| (\d+) \|", lambda g: f"| train | {int(g) - 1} |", "body splits[train].num_examples"),
    "body checksum": (r"\| `([0-9a-f]{64})` \|", lambda g: f"| `{'0' * 64}` |", ".sha256"),
    "size category": (r"size_categories:\n- (\S+)", lambda g: "size_categories:\n- 1M<n<10M", "size_categories"),
    "data_files": (r"path: (\S+)", lambda g: "path: nowhere/*.tar", "configs.default.data_files"),
    "task category": (r"task_categories:\n- (\S+)", lambda g: "task_categories:\n- robot-arms", "'robot-arms'"),
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_check_fails_on_a_card_edited_by_hand(carded, capsys, edit):
    pattern, repl, field = EDITS[edit]
    card = carded / "README.md"
    text = card.read_text()
    edited = re.sub(pattern, lambda mt: repl(mt.group(1)), text, count=1)
    assert edited != text
    card.write_text(edited)
    rc, lines = _check_cli(carded, capsys)
    assert rc == 1 and lines
    assert any(str(card) in line and field in line for line in lines), lines


def test_check_passes_and_names_a_missing_grid(carded, capsys):
    assert _check_cli(carded, capsys) == (0, [])
    (carded / "samples.png").unlink()
    rc, lines = _check_cli(carded, capsys)
    assert rc == 1 and lines == [f"dpr-data: error: {carded}/README.md: image samples.png: missing next to the card"]


def test_check_of_a_stale_card(carded, capsys):
    """A rebuilt index (another sha256) makes the card stale even when the counts still agree."""
    (carded / "index.parquet").write_bytes((carded / "index.parquet").read_bytes() + b"\0")
    rc, lines = _check_cli(carded, capsys)
    assert rc == 1 and any("index.parquet" in line for line in lines)


def test_check_without_a_card_and_without_a_manifest(scannet_build, tmp_path, capsys):
    rc, lines = _check_cli(tmp_path, capsys)
    assert rc == 1 and lines == [f"dpr-data: error: {tmp_path}/manifest.json: missing (is {tmp_path} a dpr-data output?)"]
    assert not (scannet_build / "README.md").exists()
    rc, lines = _check_cli(scannet_build, capsys)
    assert rc == 1 and len(lines) == 1 and "README.md: missing" in lines[0]


def test_unparsable_front_matter_is_one_line(carded, capsys):
    card = carded / "README.md"
    card.write_text(card.read_text().replace("license:", "license: [unclosed", 1))
    rc, lines = _check_cli(carded, capsys)
    assert rc == 1 and len(lines) == 1 and "front matter does not parse" in lines[0]


def test_hub_values():
    assert [size_category(n) for n in (0, 999, 1000, 10**6 - 1, 10**6)] == [
        "n<1K", "n<1K", "1K<n<10K", "100K<n<1M", "1M<n<10M"]
    assert invalid_enum_values("license", "other") == []
    assert invalid_enum_values("task_categories", ["robotics", "robots"]) == ["robots"]
    assert invalid_enum_values("source_datasets", ["extended|scannet", "copied"]) == ["copied"]
    assert invalid_enum_values("tags", ["anything"]) == []  # free text


BODY_EDITS = {  # kind -> (what, pattern, replacement); every number the body states is the build's
    "scannet": [
        ("rebuild command", r"--frame-skip 5", "--frame-skip 6"),
        ("config block", r'"frame_skip": 5', '"frame_skip": 4'),
        ("frames written", r"(\d+) frames selected, (\d+) written", lambda m: f"{m[1]} frames selected, {int(m[2]) + 1} written"),
        ("scene count", r"(\d+) scene\(s\) \(", lambda m: f"{int(m[1]) + 1} scene(s) ("),
        ("drop count", r"\| invalid_pose \| (\d+) \|", lambda m: f"| invalid_pose | {int(m[1]) + 2} |"),
        ("depth statistics", r"(\| train \| \d+ \| \d+ \| )(\d\.\d{3})", lambda m: f"{m[1]}0.999"),
    ],
    "demos": [
        ("rebuild command", r"--seed 0", "--seed 1"),
        ("success rate", r"success rate (\d+\.\d)%", "success rate 99.9%"),
        ("action statistics", r"\| 0 \| (-?\d\.\d{4}) \|", "| 0 | 0.5000 |"),
        ("episode limit", r"episode limit (\d+)", lambda m: f"episode limit {int(m[1]) + 5}"),
    ],
}


def test_check_catches_any_edited_number_in_the_body_and_leaves_added_prose_alone(carded, capsys):
    kind = "scannet" if read_manifest(carded).kind == "scannet" else "demos"
    card = carded / "README.md"
    original = card.read_text()
    card.write_text(original.replace("## Splits", "Notes: we used this for our 2026 runs.\n\n## Splits"))
    assert _check_cli(carded, capsys) == (0, [])  # a user's added prose is theirs
    for what, pattern, repl in BODY_EDITS[kind]:
        edited = re.sub(pattern, repl, original, count=1)
        assert edited != original, what
        card.write_text(edited)
        rc, lines = _check_cli(carded, capsys)
        assert rc == 1 and lines and all(str(card) in line for line in lines), (what, lines)
        assert any("body" in line for line in lines), (what, lines)
    card.write_text(original)
    assert _check_cli(carded, capsys) == (0, [])


def test_check_from_another_working_directory_and_of_a_card_that_names_the_manifests_paths(carded, tmp_path,
                                                                                           monkeypatch, capsys):
    m = read_manifest(carded)
    source = m.config.get("source") or m.config.get("file")
    assert source and source.startswith("/") and f"{source}" in (carded / "README.md").read_text()
    monkeypatch.chdir(tmp_path)
    assert _check_cli(carded, capsys) == (0, [])
