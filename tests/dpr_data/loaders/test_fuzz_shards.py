"""Fuzzing our own readers on damaged builds: random byte flips of a shard (its size kept, so only reading finds
them), and of the manifest and the index. Every loader either streams (what it skipped counted) or stops with one
clean line, and `verify` names the damage; never another exception, a hang, or a line printed by a C library.
Fixed seeds; about a minute."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from dpr_data.errors import DprDataError
from dpr_data.loaders import pair_loader, pretrain_loader
from dpr_data.shards.manifest import read_manifest
from dpr_data.shards.verify import verify
from tests.dpr_data.test_fuzz import deadline, mutate

CASES = 8


def _flip(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """1-4 bytes flipped anywhere (a tar header, a JPEG, a PNG, a json): the size stays the manifest's."""
    d = bytearray(data)
    where = rng.integers(0, len(d), size=int(rng.integers(1, 5)))
    for i in where:
        d[i] ^= int(rng.integers(1, 256))
    return bytes(d), f"bytes {sorted(where.tolist())} flipped"


def _one_line(e: BaseException, case: str) -> None:
    assert str(e) and "\n" not in str(e), f"{case}: not one line: {e!r}"


def _stream(make, case: str) -> None:
    """Read an epoch: it ends, or stops with one line of the kinds dpr-train prints as one line."""
    try:
        with deadline(60, case):
            loader = make()
            n = sum(1 for _ in loader)
        assert n == len(loader), f"{case}: {n} batches of {len(loader)}"
    except (DprDataError, ValueError, OSError) as e:
        _one_line(e, case)


@pytest.mark.parametrize("case", range(CASES))
def test_a_shard_with_flipped_bytes_streams_or_stops_in_one_line_and_does_not_verify(shards_skip2, tmp_path, capfd,
                                                                                   case):
    rng = np.random.default_rng(case)
    out = shutil.copytree(shards_skip2, tmp_path / "s")
    shard = out / read_manifest(out).splits["train"].shards[0].path
    data, what = _flip(shard.read_bytes(), rng)
    shard.write_bytes(data)
    name = f"case {case} ({what})"
    _stream(lambda: pretrain_loader(out, "train", batch_size=2, resolution=32, seed=case), f"pretrain, {name}")
    _stream(lambda: pair_loader(out, "train", batch_size=2, resolution=32, overlap=(0.0, 1.0), seed=case),
            f"pairs, {name}")
    report = verify(out)
    assert not report.ok and all("\n" not in p for p in report.problems), f"{name}: {report.problems}"
    assert capfd.readouterr().out == "", f"{name}: printed on stdout"
    assert "libpng" not in capfd.readouterr().err


@pytest.mark.parametrize("member", ["manifest.json", "index.parquet"])
def test_a_manifest_or_index_with_damage_is_one_line_or_read(shards_skip2, tmp_path, member):
    """The manifest is json and the index parquet: a flip or a cut is refused in one line by the readers that need
    them (or, where the damage leaves a valid file, read)."""
    rng = np.random.default_rng(1)
    for case in range(CASES):
        out = tmp_path / f"s{case}"
        shutil.copytree(shards_skip2, out)
        data, what = mutate((out / member).read_bytes(), rng)
        (out / member).write_bytes(data)
        name = f"{member} case {case} ({what})"
        _stream(lambda: pretrain_loader(out, "train", batch_size=2, resolution=32), f"pretrain, {name}")
        _stream(lambda: pair_loader(out, "train", batch_size=2, resolution=32, overlap=(0.0, 1.0)), f"pairs, {name}")
        try:
            with deadline(60, name):
                verify(out)
        except DprDataError as e:
            _one_line(e, f"verify, {name}")
