"""Fuzzing the readers of files we did not write: random byte flips and truncations of a .sens scan and of
ManiSkill's trajectory files (.h5 and .json). Each case must give a result or one clean error (a DprDataError,
one line), never another exception, a hang, or a line printed by a C library. Fixed seeds; the trajectory files'
48 cases in `make test` (about 20 s), 160 in `make test-slow`."""

from __future__ import annotations

import shutil
import signal
import zlib
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

from dpr_data.errors import DprDataError
from dpr_data.scannet.sens import SensReader, decode_color, decode_depth
from dpr_data.scannet.sens_writer import SensWriter
from tests.conftest import FIXTURES

MS3 = FIXTURES / "maniskill3" / "PickCube-v1.rgb.pd_ee_delta_pose.h5"
SCAN = FIXTURES / "scannet" / "scans" / "scene0707_00" / "scene0707_00.sens"


@contextmanager
def deadline(seconds: int, what: str):
    def hang(*_):
        raise AssertionError(f"{what}: still running after {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def mutate(data: bytes, rng: np.random.Generator, lo: int = 0) -> tuple[bytes, str]:
    """A truncation (a third of the cases) or 1-4 flipped bytes at or after `lo`."""
    if rng.random() < 1 / 3:
        n = int(rng.integers(0, len(data)))
        return data[:n], f"truncated to {n} bytes"
    d = bytearray(data)
    where = rng.integers(lo, len(d), size=int(rng.integers(1, 5)))
    for i in where:
        d[i] ^= int(rng.integers(1, 256))
    return bytes(d), f"bytes {sorted(where.tolist())} flipped"


def _clean(e: DprDataError, case: str) -> None:
    assert "\n" not in str(e) and str(e), f"{case}: not one line: {e!r}"


def read_all(path: Path, frames: int | None = None) -> int:
    with SensReader(path) as r:
        h = r.header
        entries = r.index()[:frames]
        for e in entries:
            raw = r.read(e)
            decode_color(raw.color_bytes, h.color_compression, h.color_width, h.color_height, 2, f"{path} {e.index}")
            decode_depth(raw.depth_bytes, h.depth_compression, h.depth_width, h.depth_height, f"{path} {e.index}")
    return len(entries)


@pytest.fixture(scope="module")
def small_sens(tmp_path_factory) -> Path:
    """A small scan with real JPEG colour and zlib depth (6 frames, 64x48)."""
    path = tmp_path_factory.mktemp("fuzz") / "small.sens"
    rng = np.random.default_rng(0)
    with SensWriter(path, intrinsic_color=np.eye(3), intrinsic_depth=np.eye(3), color_size=(64, 48),
                    depth_size=(64, 48), color_compression="jpeg", depth_compression="zlib_ushort") as w:
        for _ in range(6):
            color = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))[1].tobytes()
            depth = zlib.compress(rng.integers(0, 5000, (48, 64), dtype=np.uint16).tobytes())
            w.add(np.eye(4), color, depth, 1, 2)
    return path


def test_sens_reader_fuzz(small_sens, tmp_path, capfd):
    rng = np.random.default_rng(1234)
    good = small_sens.read_bytes()
    assert read_all(small_sens) == 6
    sources = [(good, None, 0)]
    if SCAN.exists():  # ScanNet's own file: its header and first frames (the rest of the 2 MB is only walked)
        sources.append((SCAN.read_bytes(), 3, 0))
    p = tmp_path / "case.sens"
    cases = 0
    for data, frames, lo in sources:
        for k in range(250 if frames is None else 100):
            hi = len(data) if frames is None else 200_000
            bad, how = mutate(data[:hi], rng, lo)
            p.write_bytes(bad + data[hi:] if frames is not None and len(bad) == hi else bad)
            case = f"case {k} ({how})"
            with deadline(10, case):
                try:
                    read_all(p, frames)
                except DprDataError as e:
                    _clean(e, case)
            cases += 1
    out, err = capfd.readouterr()
    assert out == "" and err == "", f"printed during the fuzz: {(out + err)[:300]!r}"
    assert cases >= 250


@pytest.mark.parametrize("cases", [48, pytest.param(160, marks=pytest.mark.slow)])  # about 0.4 s a case
def test_trajectory_converter_fuzz(tmp_path, capfd, cases):
    if not MS3.exists():
        pytest.skip(f"fixture missing: {MS3}")
    from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos

    rng = np.random.default_rng(99)
    h5, js = MS3.read_bytes(), MS3.with_suffix(".json").read_bytes()
    src = tmp_path / "case.h5"
    results = {"ok": 0, "error": 0}
    for k in range(cases):
        mutate_json = k % 2 == 1
        bad, how = mutate(js if mutate_json else h5, rng)
        src.write_bytes(h5 if mutate_json else bad)
        src.with_suffix(".json").write_bytes(bad if mutate_json else js)
        out = tmp_path / "out"
        shutil.rmtree(out, ignore_errors=True)
        case = f"case {k} ({'json' if mutate_json else 'h5'} {how})"
        with deadline(30, case):
            try:
                convert_demos(ConvertDemosConfig(file=src, out=out, count=1, progress=False))
                results["ok"] += 1
            except DprDataError as e:
                _clean(e, case)
                results["error"] += 1
    out_, err = capfd.readouterr()
    assert out_ == "" and err == "", f"printed during the fuzz: {(out_ + err)[:300]!r}"
    assert results["error"] > cases // 8 and sum(results.values()) == cases, results
