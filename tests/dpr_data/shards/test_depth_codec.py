"""Depth codings: png and zstd hold the same uint16 values bit for bit, every reader takes a build of either, a
damaged zstd member is one line, and a resume with another coding is refused by name."""

from __future__ import annotations

import io
import os
import shutil
import tarfile

import numpy as np
import pytest
import zstandard

from dpr_data.errors import DprDataError
from dpr_data.loaders import pair_loader, pretrain_loader
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from dpr_data.shards.decode import DecodeError, decode_member
from dpr_data.shards.depth_codec import CODECS, MEMBERS, encode_depth
from dpr_data.shards.manifest import read_manifest
from dpr_data.shards.preview import write_preview
from dpr_data.shards.verify import verify


def depth_frames():
    rng = np.random.default_rng(0)
    yield np.zeros((3, 5), np.uint16)
    yield np.full((240, 320), 65535, np.uint16)
    yield rng.integers(0, 65536, size=(240, 320)).astype(np.uint16)  # incompressible noise
    yield (np.arange(480 * 640) % 7000).astype(np.uint16).reshape(480, 640)
    yield np.asfortranarray(rng.integers(0, 5000, size=(17, 31)).astype(np.uint16))  # not C-contiguous


@pytest.mark.parametrize("codec", CODECS)
def test_every_coding_gives_back_the_same_values_bit_for_bit(codec):
    for depth in depth_frames():
        ext, data = encode_depth(depth, codec)
        assert ext == MEMBERS[codec]
        back = decode_member(ext, data)
        assert back.dtype == np.uint16 and back.shape == depth.shape and np.array_equal(back, depth)
        assert back.flags.writeable
        back2 = decode_member(ext, data)  # the header seen before: the fast path
        assert np.array_equal(back2, depth)
    with pytest.raises(ValueError, match="2-D uint16"):
        encode_depth(np.zeros((2, 2), np.float32), codec)


def _npy(a) -> bytes:
    f = io.BytesIO()
    np.save(f, a, allow_pickle=False)
    return f.getvalue()


def test_a_damaged_or_foreign_zstd_member_is_one_clean_line():
    _, good = encode_depth(np.arange(240 * 320, dtype=np.uint16).reshape(240, 320) % 5000, "zstd")
    c = zstandard.ZstdCompressor()
    zc = zstandard.ZstdCompressor(write_checksum=True)
    def header(text: bytes, major: int = 1) -> bytes:  # a .npy header of our own making
        return np.lib.format.magic(major, 0) + text.ljust(117) + b"\n"

    cases = {
        "truncated": good[: len(good) // 2],
        "flipped": good[:20] + bytes([good[20] ^ 0xFF]) + good[21:],
        "not zstd": b"\x89PNG\r\n\x1a\n" + good[8:],
        "empty": b"",
        "no checksum": c.compress(_npy(np.zeros((4, 4), np.uint16))),
        "size unknown": zstandard.ZstdCompressor(write_content_size=False, write_checksum=True).compress(
            _npy(np.zeros((4, 4), np.uint16))),
        "two frames": good + good,
        "float32 inside": zc.compress(_npy(np.zeros((4, 4), np.float32))),
        "3-D inside": zc.compress(_npy(np.zeros((2, 4, 4), np.uint16))),
        "not npy inside": zc.compress(b"hello world" * 10),
        "object array inside (would need pickle)": zc.compress(
            header(b"{'descr': '|O', 'fortran_order': False, 'shape': (1,), }") + b"\x00" * 8),
        "a header claiming 182 TiB": zc.compress(
            header(b"{'descr': '<u2', 'fortran_order': False, 'shape': (10000000, 10000000), }") + b"\x00" * 8),
        "trailing bytes after the data": zc.compress(_npy(np.zeros((4, 4), np.uint16)) + b"xx"),
        "a header past numpy's limit": zc.compress(np.lib.format.magic(2, 0) + (20000).to_bytes(4, "little")
                                                   + b" " * 20000),
    }
    for name, data in cases.items():
        with pytest.raises(DecodeError) as e:
            decode_member("depth.npy.zst", data)
        assert "\n" not in str(e.value) and str(e.value).startswith("depth.npy.zst"), (name, str(e.value))
    # a frame claiming more than a depth map could be is not inflated
    bomb = zstandard.ZstdCompressor().compress(b"\x00" * (300 * 2**20))
    with pytest.raises(DecodeError, match="at most"):
        decode_member("depth.npy.zst", bomb)


def test_a_fortran_order_npy_from_another_writer_decodes_right_every_time():
    depth = np.arange(6 * 4, dtype=np.uint16).reshape(6, 4)
    f = io.BytesIO()
    np.lib.format.write_array(f, np.asfortranarray(depth), allow_pickle=False)
    assert b"'fortran_order': True" in f.getvalue()
    data = zstandard.ZstdCompressor(write_checksum=True).compress(f.getvalue())
    for _ in range(3):  # the header cached after the first: the same array each time
        assert np.array_equal(decode_member("depth.npy.zst", data), depth)


@pytest.fixture(scope="module")
def builds(shards_skip2, zstd_skip2):
    """The same frames built with each coding (the session's shared builds: read only)."""
    return {"png": shards_skip2, "zstd": zstd_skip2}


def _depth_members(out):
    m = read_manifest(out)
    found = {}
    for split in m.splits.values():
        for shard in split.shards:
            with tarfile.open(out / shard.path) as tar:
                for t in tar:
                    key, ext = t.name.split(".", 1)
                    if ext.startswith("depth."):
                        found[key] = (ext, decode_member(ext, tar.extractfile(t).read()))
    return found


def test_a_zstd_build_holds_the_png_builds_depth_and_every_reader_takes_it(builds, tmp_path):
    png, zst = _depth_members(builds["png"]), _depth_members(builds["zstd"])
    assert png.keys() == zst.keys() and png
    for k in png:
        assert png[k][0] == "depth.png" and zst[k][0] == "depth.npy.zst" and np.array_equal(png[k][1], zst[k][1])
    assert read_manifest(builds["zstd"]).config["depth_codec"] == "zstd"
    assert "depth_codec" not in read_manifest(builds["png"]).config  # as builds from before the option
    for codec, out in builds.items():
        r = verify(out)
        assert r.ok, (codec, r.problems)
        write_preview(out, tmp_path / f"{codec}.png")
    import cv2

    a, b = (cv2.imread(str(tmp_path / f"{c}.png")) for c in CODECS)  # the depth tiles drawn from either coding
    assert a is not None and np.array_equal(a, b)
    # the same seed gives the same batches from either build: the depth decodes to the same values
    a, b = (next(iter(pretrain_loader(builds[c], "train", batch_size=4, resolution=64, seed=3))) for c in CODECS)
    for k in a:
        if k != "key":
            assert np.array_equal(a[k].numpy(), b[k].numpy()), k
    assert a["key"] == b["key"]
    pa_, pb_ = (next(iter(pair_loader(builds[c], "train", batch_size=2, resolution=64, seed=1))) for c in CODECS)
    for k in pa_:
        if hasattr(pa_[k], "numpy"):
            assert np.array_equal(pa_[k].numpy(), pb_[k].numpy()), k


def test_the_card_of_a_zstd_build_names_its_depth_member_and_passes_its_check(builds, tmp_path):
    from dpr_data.cards.card import CARD_NAME, write_card
    from dpr_data.cards.check import check_card

    out = tmp_path / "shards"
    shutil.copytree(builds["zstd"], out)
    write_card(out)
    assert check_card(out) == []
    text = (out / CARD_NAME).read_text()
    assert "depth.npy.zst" in text and "depth.png" not in text
    # the card's plain-webdataset snippet, run as a user would from the folder, decodes the same depth
    snippet = text.split("With plain `webdataset`", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict = {}
    cwd = os.getcwd()
    os.chdir(out)
    try:
        exec(snippet, scope)
    finally:
        os.chdir(cwd)
    want = _depth_members(out)[scope["sample"]["__key__"]][1]
    assert scope["depth"].dtype == np.uint16 and np.array_equal(scope["depth"], want)


def test_a_resume_with_another_coding_is_refused_by_name(builds, sample_source, tmp_path):
    out = tmp_path / "shards"
    shutil.copytree(builds["png"], out)
    with pytest.raises(DprDataError, match="depth_codec: 'png' \\(the default\\) -> 'zstd'"):
        build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=2, workers=1, depth_codec="zstd",
                                         progress=False))
    # nothing written changed, and the same options still resume (up to date)
    r = build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=2, workers=1, progress=False))
    assert r.ok
    # and the other way: a zstd build resumed without the option
    out = tmp_path / "zstd"
    shutil.copytree(builds["zstd"], out)
    with pytest.raises(DprDataError, match="depth_codec: 'zstd' -> 'png' \\(the default\\)"):
        build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=2, workers=1, progress=False))


def test_a_cut_zstd_member_in_a_shard_is_skipped_and_counted_by_the_loader(builds, tmp_path):
    out = tmp_path / "shards"
    shutil.copytree(builds["zstd"], out)
    shard = out / read_manifest(out).splits["train"].shards[0].path
    with tarfile.open(shard) as tar:
        members = [(t, tar.extractfile(t).read()) for t in tar]
    with tarfile.open(shard, "w", format=tarfile.USTAR_FORMAT) as tar:
        for k, (t, data) in enumerate(members):
            if t.name.endswith(".depth.npy.zst") and k < 6:  # the shard keeps its size: only the member is damaged
                data = data[:100] + bytes([data[100] ^ 0x01]) + data[101:] if k < 3 else data[:40] + bytes(len(data) - 40)
            t.size = len(data)
            tar.addfile(t, io.BytesIO(data))
    r = verify(out)
    assert not r.ok and sum("depth.npy.zst: undecodable zstd" in p for p in r.problems) == 2, r.problems
    damaged = {t.name.split(".", 1)[0] for k, (t, _) in enumerate(members) if t.name.endswith(".depth.npy.zst") and k < 6}
    L = pretrain_loader(out, "train", batch_size=1, resolution=64, seed=0)
    got = [key for b in L for key in b["key"]]
    assert L.errors == 2 and len(damaged) == 2 and not damaged & set(got), (damaged, got)
