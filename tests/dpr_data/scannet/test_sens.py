"""The streaming .sens reader against a file written by ScanNet's own C++ writer, and its bad inputs."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from dpr_data.errors import SourceError, UnsupportedFormatError
from dpr_data.scannet.sens import SensReader, decode_color, decode_depth
from dpr_data.scannet.sens_writer import SensWriter


def _decode_all(path):
    with SensReader(path) as r:
        h = r.header
        out = []
        for e in r.index():
            raw = r.read(e)
            out.append((e, decode_color(raw.color_bytes, h.color_compression, h.color_width, h.color_height),
                        decode_depth(raw.depth_bytes, h.depth_compression, h.depth_width, h.depth_height)))
        return h, out


def test_fixture_decodes_exactly_to_truth(scannet_fixture):
    truth = np.load(scannet_fixture / "truth.npz")
    h, frames = _decode_all(scannet_fixture / "scene0707_00.sens")
    assert (h.version, h.sensor_name, h.num_frames) == (4, "StructureSensor", 8)
    assert (h.color_compression, h.depth_compression, h.depth_shift) == ("raw", "zlib_ushort", 1000.0)
    assert (h.color_width, h.color_height, h.depth_width, h.depth_height) == (324, 242, 160, 120)
    # the file holds float32: equal to the float64 truth to float32 precision
    np.testing.assert_allclose(h.intrinsic_color, truth["intrinsic_color"], rtol=1e-6)
    np.testing.assert_allclose(h.intrinsic_depth, truth["intrinsic_depth"], rtol=1e-6)
    assert len(frames) == 8  # the 5 IMU records after the frames are not frames
    for i, (e, bgr, depth) in enumerate(frames):
        assert e.index == i
        np.testing.assert_array_equal(bgr[..., ::-1], truth["color"][i])
        np.testing.assert_array_equal(depth, truth["depth_raw"][i])
        np.testing.assert_array_equal(e.camera_to_world, truth["camera_to_world"][i])
    assert not np.isfinite(frames[3][0].camera_to_world).any()
    assert all(np.isfinite(f[0].camera_to_world).all() for j, f in enumerate(frames) if j != 3)


def test_imu_records_follow_the_frames(scannet_fixture):
    path = scannet_fixture / "scene0707_00.sens"
    with SensReader(path) as r:
        last = r.index()[-1]
        end = last.color_offset + last.color_size + last.depth_size
    data = path.read_bytes()
    (n_imu,) = struct.unpack_from("<Q", data, end)
    assert n_imu == 5 and len(data) == end + 8 + 128 * n_imu


def test_frame_skip_selects_every_kth_frame(scannet_fixture):
    with SensReader(scannet_fixture / "scene0707_00.sens") as r:
        assert [e.index for e in r.index(3)] == [0, 3, 6]


def _write(path, n=3, depth_compression="zlib_ushort", version=None):
    rng = np.random.default_rng(0)
    depths = [rng.integers(0, 5000, (6, 8), dtype=np.uint16) for _ in range(n)]
    with SensWriter(path, intrinsic_color=np.eye(3), intrinsic_depth=np.eye(3), color_size=(8, 6),
                    depth_size=(8, 6), color_compression="raw", depth_compression=depth_compression) as w:
        for d in depths:
            payload = zlib.compress(d.tobytes()) if depth_compression == "zlib_ushort" else d.tobytes()
            w.add(np.eye(4), bytes(8 * 6 * 3), payload, 1, 2)
    if version is not None:
        data = bytearray(path.read_bytes())
        data[:4] = struct.pack("<I", version)
        path.write_bytes(bytes(data))
    return depths


def test_writer_round_trip(tmp_path):
    depths = _write(tmp_path / "a.sens")
    _, frames = _decode_all(tmp_path / "a.sens")
    for d, (_, _, got) in zip(depths, frames):
        np.testing.assert_array_equal(got, d)


def test_truncated_file_names_the_frame(tmp_path):
    p = tmp_path / "a.sens"
    _write(p)
    p.write_bytes(p.read_bytes()[:-150])
    with SensReader(p) as r, pytest.raises(SourceError, match=r"a\.sens: truncated at frame 2"):
        r.index()


def test_wrong_version_is_refused(tmp_path):
    _write(tmp_path / "a.sens", version=3)
    with pytest.raises(UnsupportedFormatError, match="version 3, expected 4"):
        SensReader(tmp_path / "a.sens")


def test_occi_depth_is_unsupported():
    with pytest.raises(UnsupportedFormatError, match="occi_ushort"):
        decode_depth(b"x", "occi_ushort", 8, 6, "f.sens frame 0")


def test_corrupt_payloads_name_the_frame():
    with pytest.raises(SourceError, match="f.sens frame 7: undecodable zlib depth"):
        decode_depth(b"not zlib", "zlib_ushort", 8, 6, "f.sens frame 7")
    with pytest.raises(SourceError, match="f.sens frame 7: undecodable JPEG"):
        decode_color(b"\xff\xd8garbage", "jpeg", 8, 6, 1, "f.sens frame 7")


def test_missing_file_is_one_clear_error(tmp_path):
    with pytest.raises(SourceError, match="nope.sens: cannot open"):
        SensReader(tmp_path / "nope.sens")


def test_a_damaged_frame_count_or_payload_size_is_named_as_such(tmp_path):
    p = tmp_path / "a.sens"
    _write(p)
    good = p.read_bytes()
    with SensReader(p) as r:
        count_at = r.header.frames_offset - 8  # the uint64 frame count ends the header
        first_frame = r.header.frames_offset
    for byte, message in [(7, r"truncated, or its frame count is damaged: the header claims \d+ frames, the \d+ bytes after it hold at most \d+ frame"),
                          (0, r"truncated at frame 3: the header claims 4 frames, the file ends after 3")]:
        data = bytearray(good)
        data[count_at + byte] ^= 0x80 if byte == 7 else 0x07  # 3 -> a huge count / 3 -> 4
        p.write_bytes(bytes(data))
        with pytest.raises(SourceError, match=message):
            with SensReader(p) as r:
                r.index()
    data = bytearray(good)
    data[first_frame + 64 + 16 + 8 + 7] ^= 0xC0  # the first frame's depth_size, high byte
    p.write_bytes(bytes(data))
    with SensReader(p) as r, pytest.raises(SourceError, match=r"corrupt frame header 0: it claims a 144-byte colour and "
                                                               r"a \d+-byte depth payload, more than any encoding"):
        r.index()
