"""verify on damaged copies of a real demos build: each problem named on one line, nothing printed by the codecs."""

from __future__ import annotations

import shutil

import pytest

from dpr_data.cli import main
from dpr_data.shards.writer import TarFileWriter, iter_tar_samples


def _damage_member(shard, member: str, damage) -> str:
    samples = list(iter_tar_samples(shard))
    w = TarFileWriter(shard)
    for i, (k, m) in enumerate(samples):
        w.add(k, {**m, member: damage(m[member])} if i == 1 else m)
    w.close()
    return samples[1][0]


def _flip(b: bytes) -> bytes:
    d = bytearray(b)
    d[len(d) // 2] ^= 0x10
    return bytes(d)


@pytest.mark.parametrize("member,damage,says", [
    ("base_camera.png", _flip, "fails its CRC"),
    ("base_camera.png", lambda b: b[: len(b) // 2], "truncated"),
    ("hand_camera.png", lambda b: b[:40], "truncated"),
])
def test_a_damaged_png_is_named_and_libpng_prints_nothing(ms2_demos, member, damage, says, tmp_path, capfd):
    out = tmp_path / "demos"
    shutil.copytree(ms2_demos, out)
    shard = sorted((out / "train").glob("*.tar"))[0]
    key = _damage_member(shard, member, damage)
    capfd.readouterr()
    assert main(["verify", str(out)]) == 1
    out_, err = capfd.readouterr()  # file-descriptor level: what a C library writes to stderr is caught too
    assert "libpng" not in err and "libpng" not in out_, err
    named = [line for line in err.splitlines() if key in line]
    assert named and says in named[0] and member in named[0], err


def _rewrite_index(out, edit) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(out / "index.parquet")
    rows = table.to_pylist()
    edit(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), out / "index.parquet")


def _swap(rows, i, j, *fields):
    for f in fields:
        rows[i][f], rows[j][f] = rows[j][f], rows[i][f]


@pytest.mark.parametrize("fields,says", [
    (("scene", "frame"), "index.parquet's frame is"),
    (("camera_to_world",), "camera_to_world differs from the sample's json"),
    (("depth_mean_m", "depth_valid_fraction"), "index.parquet's depth_valid_fraction is"),
    (("timestamp_color",), "index.parquet's timestamp_color is"),
])
def test_index_rows_that_disagree_with_their_samples_are_named(shards_skip2, tmp_path, capsys, fields, says):
    """The frame-pair loader plans from the index alone: rows swapped between frames must not verify."""
    out = shutil.copytree(shards_skip2, tmp_path / "s")
    _rewrite_index(out, lambda rows: _swap(rows, 0, 5, *fields))
    assert main(["verify", str(out)]) == 1
    err = capsys.readouterr().err
    assert says in err and err.count("dpr-data: error:") >= 2, err  # both rows of the swap are named


def test_whole_index_rows_in_another_order_than_their_shard_are_named(shards_skip2, tmp_path, capsys):
    """Rows swapped whole (keys too) agree with their samples one by one, but the pair loader takes a frame's
    position in its shard from the index's order."""
    out = shutil.copytree(shards_skip2, tmp_path / "s")

    def swap_first_two_of_a_shard(rows):
        shard = rows[0]["shard"]
        i, j = [k for k, r in enumerate(rows) if r["shard"] == shard][:2]
        rows[i], rows[j] = rows[j], rows[i]

    _rewrite_index(out, swap_first_two_of_a_shard)
    assert main(["verify", str(out)]) == 1
    err = capsys.readouterr().err
    assert "samples in another order than the shard holds them (row 0 of the shard's rows is" in err, err


def test_demo_index_rows_that_disagree_with_their_steps_are_named(ms3_demos, tmp_path, capsys):
    out = shutil.copytree(ms3_demos, tmp_path / "d")
    assert main(["verify", str(out)]) == 0
    capsys.readouterr()
    _rewrite_index(out, lambda rows: (_swap(rows, 0, 1, "seed"), rows[2].update(length=rows[2]["length"] + 1)))
    assert main(["verify", str(out)]) == 1
    err = capsys.readouterr().err
    assert "the index's seed is" in err and "the index's length is" in err, err
