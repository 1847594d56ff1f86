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
