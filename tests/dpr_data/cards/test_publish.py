"""publish: real copies to a folder and to an fsspec URL, every copy verified; corrupt copies refused."""

from __future__ import annotations

import shutil

import fsspec
import pytest

from dpr_data.cards import publish as publish_mod
from dpr_data.cards.check import check_card
from dpr_data.cli import main
from dpr_data.shards.manifest import read_manifest
from dpr_data.shards.verify import sha256_file, verify


def _tree(root) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _publish_cli(out, dest, capsys) -> tuple[int, list[str]]:
    rc = main(["publish", str(out), str(dest)])
    err = capsys.readouterr().err.splitlines()
    return rc, [line for line in err if line.startswith("dpr-data: error:")]


def test_publish_to_a_folder_copies_and_verifies(carded, tmp_path, capsys):
    dest = tmp_path / "published"
    assert _publish_cli(carded, dest, capsys) == (0, [])
    m = read_manifest(dest)
    shards = [s for rec in m.splits.values() for s in rec.shards]
    assert all(sha256_file(dest / s.path) == s.sha256 for s in shards)
    expected = {s.path for s in shards} | {"manifest.json", "index.parquet", "README.md", "samples.png"}
    if m.kind == "maniskill-demos":
        expected.add("stats.json")
    assert set(_tree(dest)) == expected  # no temporaries left
    assert verify(dest).ok and check_card(dest) == []  # the copy is a complete, checkable build


def test_publish_to_an_fsspec_url(carded, capsys):
    url = f"memory://publish-{carded.parent.name}/{carded.name}"
    assert _publish_cli(carded, url, capsys) == (0, [])
    fs, root = fsspec.core.url_to_fs(url)
    m = read_manifest(carded)
    for rec in m.splits.values():
        for s in rec.shards:
            assert fs.cat_file(f"{root}/{s.path}") == (carded / s.path).read_bytes()
    assert fs.cat_file(f"{root}/README.md") == (carded / "README.md").read_bytes()
    fs.rm(root, recursive=True)


def _flip_a_byte_of_shards(monkeypatch):
    real = publish_mod.copy_file

    def corrupting_copy(src, fs, dst):
        sha = real(src, fs, dst)
        if src.suffix == ".tar":
            data = bytearray(fs.cat_file(dst))
            data[len(data) // 2] ^= 0xFF
            with fs.open(dst, "wb") as f:
                f.write(bytes(data))
        return sha

    monkeypatch.setattr(publish_mod, "copy_file", corrupting_copy)


def test_a_corrupt_copy_is_refused_and_the_old_copy_left_intact(carded, tmp_path, capsys, monkeypatch):
    dest = tmp_path / "published"
    assert _publish_cli(carded, dest, capsys)[0] == 0
    before = _tree(dest)
    # the build changes (a new card), and this time the copy of a shard goes wrong on the way
    (carded / "README.md").write_text((carded / "README.md").read_text().replace("## Limitations", "## Limits"))
    _flip_a_byte_of_shards(monkeypatch)
    rc, lines = _publish_cli(carded, dest, capsys)
    assert rc == 1 and len(lines) == 1
    assert "the copy is corrupt" in lines[0] and ".tar" in lines[0] and str(dest) in lines[0]
    assert _tree(dest) == before  # nothing replaced, no temporaries left


def test_a_corrupt_copy_to_a_fresh_folder_leaves_nothing(carded, tmp_path, capsys, monkeypatch):
    _flip_a_byte_of_shards(monkeypatch)
    dest = tmp_path / "fresh"
    rc, lines = _publish_cli(carded, dest, capsys)
    assert rc == 1 and len(lines) == 1
    assert _tree(dest) == {}


def test_a_corrupt_source_shard_is_refused(carded, tmp_path, capsys):
    shard = carded / read_manifest(carded).splits["train"].shards[0].path
    data = bytearray(shard.read_bytes())
    data[1000] ^= 0x01
    shard.write_bytes(bytes(data))
    rc, lines = _publish_cli(carded, tmp_path / "d", capsys)
    assert rc == 1 and len(lines) == 1 and str(shard) in lines[0] and "dpr-data verify" in lines[0]
    assert _tree(tmp_path / "d") == {}


def test_a_card_that_fails_its_check_is_not_published(carded, tmp_path, capsys):
    card = carded / "README.md"
    card.write_text(card.read_text().replace("num_examples:", "num_examples: 1 #", 1))
    rc, lines = _publish_cli(carded, tmp_path / "d", capsys)
    assert rc == 1 and len(lines) == 1 and "num_examples" in lines[0] and "dpr-data card" in lines[0]
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("dest", ["hf://datasets/someone/some-data", "hf://someone/a-model"])
def test_the_hub_without_a_token_is_one_line(carded, capsys, monkeypatch, dest):
    import huggingface_hub

    monkeypatch.setattr(huggingface_hub, "get_token", lambda: None)
    rc, lines = _publish_cli(carded, dest, capsys)
    assert rc == 1 and len(lines) == 1
    assert ("no Hugging Face token" if "datasets" in dest else "only dataset repositories") in lines[0]


def test_the_commands_as_users_run_them(scannet_build, tmp_path):
    """card, card --check and publish through the real entry point, in a subprocess."""
    import shutil

    from tests.dpr_data.test_cli import dpr_data

    out = tmp_path / "b"
    shutil.copytree(scannet_build, out)
    r = dpr_data("card", out)
    assert r.returncode == 0 and (out / "README.md").is_file(), r.stderr
    r = dpr_data("card", out, "--check")
    assert r.returncode == 0 and r.stdout.strip() == f"{out}/README.md: OK", r.stderr
    r = dpr_data("publish", out, tmp_path / "dest")
    assert r.returncode == 0 and "sha256 verified" in r.stdout, r.stderr
    r = dpr_data("card", out, "--samples", "0")
    assert r.returncode == 1 and r.stderr.strip() == "dpr-data: error: --samples must be >= 1, got 0"


@pytest.fixture
def two_builds(sample_source, scannet_build, tmp_path):
    """The sample in many small shards (published first) and the card fixture's build in fewer (published over it)."""
    from dpr_data.cards.card import write_card
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    many = tmp_path / "many"
    build_scannet(BuildScanNetConfig(source=sample_source, out=many, frame_skip=5, shard_max_samples=2, workers=1,
                                     progress=False))
    write_card(many)
    few = tmp_path / "few"
    shutil.copytree(scannet_build, few)
    write_card(few)
    return many, few


def _shards_at(dest) -> set[str]:
    return {p.relative_to(dest).as_posix() for p in dest.rglob("*.tar")}


def test_publishing_over_an_earlier_build_removes_its_extra_shards(two_builds, tmp_path, capsys):
    many, few = two_builds
    dest = tmp_path / "dest"
    assert _publish_cli(many, dest, capsys) == (0, [])
    assert len(_shards_at(dest)) > len(read_manifest(few).splits["train"].shards)
    assert _publish_cli(few, dest, capsys) == (0, [])
    m = read_manifest(dest)
    assert _shards_at(dest) == {s.path for rec in m.splits.values() for s in rec.shards}  # what the card's glob sees
    assert set(_tree(dest)) == set(_tree(few)) and verify(dest).ok and check_card(dest) == []


def test_a_publish_killed_while_moving_leaves_no_manifest_and_its_rerun_finishes(two_builds, tmp_path, capsys,
                                                                                monkeypatch):
    import fsspec.implementations.local as local

    many, few = two_builds
    dest = tmp_path / "dest"
    assert _publish_cli(many, dest, capsys) == (0, [])
    real_mv, moved = local.LocalFileSystem.mv, []

    def killed_after_two(self, a, b, **kw):
        if len(moved) == 2:
            raise KeyboardInterrupt  # as a kill between two moves
        moved.append(b)
        return real_mv(self, a, b, **kw)

    monkeypatch.setattr(local.LocalFileSystem, "mv", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        publish_mod.publish(few, dest)
    monkeypatch.setattr(local.LocalFileSystem, "mv", real_mv)
    assert not (dest / "manifest.json").exists()  # no reader sees the old manifest over the new shards
    assert any(p.name.endswith(".tmp") for p in dest.rglob(".*")) and (dest / ".dpr-publish.json").exists()
    assert _publish_cli(few, dest, capsys) == (0, [])
    assert set(_tree(dest)) == set(_tree(few)) and verify(dest).ok  # stale shards and temporaries gone


def test_a_publish_killed_while_moving_then_a_publish_of_another_build_leaves_only_the_other(two_builds, tmp_path,
                                                                                              capsys, monkeypatch):
    import fsspec.implementations.local as local

    many, few = two_builds
    dest = tmp_path / "dest"
    real_mv = local.LocalFileSystem.mv

    def killed_before_the_manifest(self, a, b, **kw):
        if b.endswith("manifest.json"):
            raise KeyboardInterrupt
        return real_mv(self, a, b, **kw)

    monkeypatch.setattr(local.LocalFileSystem, "mv", killed_before_the_manifest)
    with pytest.raises(KeyboardInterrupt):
        publish_mod.publish(many, dest)  # into an empty DEST: no manifest there names what was moved
    monkeypatch.setattr(local.LocalFileSystem, "mv", real_mv)
    assert len(_shards_at(dest)) > len(_shards_at(few)) and not (dest / "manifest.json").exists()
    assert _publish_cli(few, dest, capsys) == (0, [])
    assert set(_tree(dest)) == set(_tree(few)) and verify(dest).ok  # the first build's moved shards are gone


@pytest.mark.parametrize("ledger", ['{"stale": null}', '[1]', '{"files": [3]}', "{not json"])
def test_a_ledger_that_is_not_one_is_one_line_and_nothing_moves(carded, tmp_path, capsys, ledger):
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / ".dpr-publish.json").write_text(ledger)
    rc, lines = _publish_cli(carded, dest, capsys)
    assert rc == 1 and len(lines) == 1 and ".dpr-publish.json" in lines[0] and "delete it" in lines[0], lines
    assert sorted(p.name for p in dest.iterdir()) == [".dpr-publish.json"]


def test_a_build_with_a_shard_missing_or_cut_is_not_published(carded, tmp_path, capsys):
    shards = [s.path for rec in read_manifest(carded).splits.values() for s in rec.shards]
    (carded / shards[0]).unlink()
    rc, lines = _publish_cli(carded, tmp_path / "d", capsys)
    assert rc == 1 and len(lines) == 1 and f"{shards[0]}: missing" in lines[0] and "nothing published" in lines[0]
    assert not (tmp_path / "d").exists()


def test_a_dest_that_is_a_file_is_one_line(carded, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    rc, lines = _publish_cli(carded, tmp_path / "afile", capsys)
    assert rc == 1 and lines == [f"dpr-data: error: {tmp_path / 'afile'}: exists and is not a folder"]
    assert (tmp_path / "afile").read_text() == "x"
