"""build-scannet end to end on real files: ScanNet's fixture, the procedural sample, and damaged copies."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds

from dpr_data.errors import OutputError
from dpr_data.scannet.build import STAGING, BuildFailed, build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from dpr_data.scannet.sens import SensReader
from dpr_data.scannet.splits import keep_fraction
from dpr_data.shards.manifest import read_manifest
from dpr_data.shards.verify import verify
from tests.conftest import killed_at, tree_bytes


def cfg(src, out, **kw) -> BuildScanNetConfig:
    kw.setdefault("frame_skip", 2)
    kw.setdefault("workers", 1)
    return BuildScanNetConfig(source=Path(src), out=Path(out), progress=False, **kw)


@pytest.fixture(scope="module")
def fixture_build(scannet_fixture, tmp_path_factory):
    src = tmp_path_factory.mktemp("fx") / "source"
    (src / "scans_test").mkdir(parents=True)
    shutil.copytree(scannet_fixture, src / "scans_test" / "scene0707_00")
    out = src.parent / "out"
    report = build_scannet(cfg(src, out, frame_skip=1, size="160x120"))
    return out, report


def test_fixture_frames_are_stored_exactly(fixture_build, scannet_fixture):
    out, report = fixture_build
    truth = np.load(scannet_fixture / "truth.npz")
    m = report.manifest
    assert report.ok and m.complete
    assert m.splits["test"].num_samples == 7
    scene = m.scenes["scene0707_00"]
    assert (scene.frames_read, scene.frames_written, scene.dropped, scene.status) == (8, 7, {"invalid_pose": 1}, "ok")
    samples = list(wds.WebDataset([str(out / s.path) for s in m.splits["test"].shards], shardshuffle=False))
    assert [s["__key__"] for s in samples] == [f"scene0707_00/{i:06d}" for i in (0, 1, 2, 4, 5, 6, 7)]
    for s in samples:
        meta = json.loads(s["json"])
        i = meta["frame_index"]
        depth = cv2.imdecode(np.frombuffer(s["depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        np.testing.assert_array_equal(depth, truth["depth_raw"][i])  # depth_shift 1000: raw is millimetres
        np.testing.assert_array_equal(np.array(meta["camera_to_world"], np.float32), truth["camera_to_world"][i])
        np.testing.assert_allclose(meta["intrinsics"], truth["intrinsic_depth"], rtol=1e-6)
        assert meta["depth_unit"] == 0.001 and (meta["width"], meta["height"]) == (160, 120)
        assert meta["timestamp_color"] is not None and meta["scene_id"] == "scene0707_00"
        # the colour, registered into the depth grid, against an independent route: a homography warp of
        # the truth image, JPEG-encoded the same way. Rows from 16 on (the top rows of the depth view lie
        # outside the colour view, where the two border rules differ, and JPEG works in 16-row blocks).
        H = truth["intrinsic_color"] @ np.linalg.inv(truth["intrinsic_depth"])
        ref = cv2.warpPerspective(truth["color"][i][..., ::-1], H, (160, 120),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        ref_jpg = cv2.imencode(".jpg", ref, [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
        got = cv2.imdecode(np.frombuffer(s["jpg"], np.uint8), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(got[16:], cv2.imdecode(ref_jpg, cv2.IMREAD_COLOR)[16:])


def test_index_has_a_row_per_sample(fixture_build):
    out, report = fixture_build
    t = pq.read_table(out / "index.parquet")
    assert t.num_rows == 7
    assert set(t.column_names) >= {"key", "split", "shard", "scene", "frame", "camera_to_world",
                                   "depth_valid_fraction", "depth_mean_m"}
    assert t["shard"][0].as_py() == "test/scannet-test-000000.tar"
    assert 0 < t["depth_valid_fraction"][0].as_py() <= 1


def test_shards_list_with_tar(fixture_build):
    out, report = fixture_build
    names = subprocess.run(["tar", "-tf", str(out / "test/scannet-test-000000.tar")], capture_output=True,
                           text=True, check=True).stdout.split()
    assert names[:3] == ["scene0707_00/000000.jpg", "scene0707_00/000000.depth.png", "scene0707_00/000000.json"]
    assert len(names) == 21


def test_any_number_of_workers_gives_identical_bytes(sample_source, tmp_path):
    a = build_scannet(cfg(sample_source, tmp_path / "a", workers=1, shard_max_samples=4))
    b = build_scannet(cfg(sample_source, tmp_path / "b", workers=2, shard_max_samples=4))
    assert a.ok and b.ok
    assert len(a.manifest.splits["train"].shards) == 3  # 10 train samples at 4 per shard
    ta, tb = tree_bytes(tmp_path / "a"), tree_bytes(tmp_path / "b")
    assert ta.keys() == tb.keys() and ta == tb
    assert not (tmp_path / "a" / STAGING).exists()


def test_samples_and_drops(sample_source, tmp_path):
    r = build_scannet(cfg(sample_source, tmp_path / "o"))
    # 22 frames, every 2nd: 11 read per scene; frame 20 lost tracking
    for sid, split in (("scene0000_00", "train"), ("scene0011_00", "val")):
        s = r.manifest.scenes[sid]
        assert (s.split, s.frames_read, s.frames_written, s.dropped) == (split, 11, 10, {"invalid_pose": 1})
    with pytest.raises(BuildFailed, match=r"wrote no frames .* 20 dropped for invalid_depth, 2 dropped for invalid_pose"):
        build_scannet(cfg(sample_source, tmp_path / "d", max_invalid_depth=0.0))
    m = read_manifest(tmp_path / "d")  # the drops are recorded; the build is left incomplete
    s = m.scenes["scene0000_00"]
    assert not m.complete and s.frames_written == 0 and s.dropped == {"invalid_depth": 10, "invalid_pose": 1}


def test_rerun_is_up_to_date_and_repairs_a_damaged_shard(sample_source, tmp_path):
    out = tmp_path / "o"
    build_scannet(cfg(sample_source, out, shard_max_samples=4))
    before = tree_bytes(out)
    assert build_scannet(cfg(sample_source, out, shard_max_samples=4)).up_to_date
    shard = out / "val" / "scannet-val-000001.tar"
    data = bytearray(shard.read_bytes())
    data[3000] ^= 0xFF
    shard.write_bytes(bytes(data))
    r = build_scannet(cfg(sample_source, out, shard_max_samples=4))
    assert not r.up_to_date and r.ok
    assert tree_bytes(out) == before


def test_resume_after_sigkill_equals_an_uninterrupted_build(sample_source, tmp_path):
    ref = tmp_path / "ref"
    build_scannet(cfg(sample_source, ref, frame_skip=1, shard_max_samples=8))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "dpr_data.cli", "build-scannet", str(sample_source), str(out), "--frame-skip", "1",
           "--shard-max-samples", "8", "--workers", "1", "--no-progress"]
    killed_at(cmd, "unit:1", 300)  # right after its first scene chunk is staged
    assert not read_manifest(out).complete, "the build finished before it could be killed"
    for p in out.rglob("*.tar"):
        assert not p.name.startswith("."), p  # no partial shard under a final name
    subprocess.run(cmd, check=True)
    assert tree_bytes(out) == tree_bytes(ref)


def test_verify_catches_one_flipped_byte(sample_source, tmp_path):
    out = tmp_path / "o"
    build_scannet(cfg(sample_source, out))
    assert verify(out).ok
    shard = out / "train" / "scannet-train-000000.tar"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    report = verify(out)
    assert not report.ok
    assert any("scannet-train-000000.tar: sha256 differs" in p for p in report.problems)


def _frame_offsets(sens: Path, i: int):
    with SensReader(sens) as r:
        e = r.index()[i]
    return e.color_offset, e.color_size


def test_bad_scenes_are_recorded_and_the_others_built(source_copy, tmp_path):
    bad = source_copy / "scans" / "scene0011_00" / "scene0011_00.sens"
    off, size = _frame_offsets(bad, 4)
    with open(bad, "r+b") as f:  # frame 4's JPEG becomes zeros
        f.seek(off)
        f.write(bytes(size))
    r = build_scannet(cfg(source_copy, tmp_path / "o"))
    assert len(r.errors) == 1 and "scene0011_00.sens frame 4: undecodable JPEG" in r.errors[0]
    m = r.manifest
    assert m.scenes["scene0011_00"].status == "error" and "frame 4" in m.scenes["scene0011_00"].error
    assert m.scenes["scene0000_00"].status == "ok" and m.splits["train"].num_samples == 10
    assert m.splits["val"].num_samples == 0  # nothing of a failed scene is written
    assert verify(tmp_path / "o").ok


def test_truncated_wrong_version_and_missing_scans(source_copy, tmp_path):
    scans = source_copy / "scans"
    a = scans / "scene0011_00" / "scene0011_00.sens"
    a.write_bytes(a.read_bytes()[: a.stat().st_size // 2])
    b = scans / "scene0000_00" / "scene0000_00.sens"
    data = bytearray(b.read_bytes())
    data[0] = 3
    b.write_bytes(bytes(data))
    (scans / "scene0001_00").mkdir()  # a scene folder with nothing in it
    with pytest.raises(BuildFailed, match=r"wrote no frames \(3 scene\(s\) found, .* 3 failed"):
        build_scannet(cfg(source_copy, tmp_path / "o"))  # every scene failed: nothing was written
    m = read_manifest(tmp_path / "o")
    errs = {sid: s.error for sid, s in m.scenes.items()}
    assert "scene0011_00.sens: truncated at frame" in errs["scene0011_00"]
    assert "scene0000_00.sens: .sens format version 3, expected 4" in errs["scene0000_00"]
    assert "scene0001_00.sens: missing" in errs["scene0001_00"]
    assert not m.complete  # a rerun (once the scans are repaired) resumes it


def test_on_error_fail_stops_at_the_first(source_copy, tmp_path):
    a = source_copy / "scans" / "scene0000_00" / "scene0000_00.sens"
    a.write_bytes(a.read_bytes()[:1000])
    with pytest.raises(BuildFailed, match="scene0000_00.sens: truncated"):
        build_scannet(cfg(source_copy, tmp_path / "o", on_error="fail"))


def test_output_built_with_other_options_is_refused(sample_source, tmp_path):
    out = tmp_path / "o"
    build_scannet(cfg(sample_source, out))
    before = tree_bytes(out)
    with pytest.raises(OutputError, match=r"built with other options \(frame_skip: 2 -> 3\)"):
        build_scannet(cfg(sample_source, out, frame_skip=3))
    assert tree_bytes(out) == before  # nothing damaged
    r = build_scannet(cfg(sample_source, out, frame_skip=3, overwrite=True))
    assert r.manifest.scenes["scene0000_00"].frames_read == 8
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not empty and holds no manifest.json"):
        build_scannet(cfg(sample_source, other))


def test_scene_in_no_split_list_is_skipped_unless_assigned(source_copy, tmp_path):
    shutil.copytree(source_copy / "scans" / "scene0000_00", source_copy / "scans" / "scene9999_00")
    os.rename(source_copy / "scans/scene9999_00/scene0000_00.sens", source_copy / "scans/scene9999_00/scene9999_00.sens")
    r = build_scannet(cfg(source_copy, tmp_path / "a"))
    assert "scene9999_00" in r.manifest.skipped and "scene9999_00" not in r.manifest.scenes
    r = build_scannet(cfg(source_copy, tmp_path / "b", split="train"))
    assert r.manifest.scenes["scene9999_00"].split == "train" and r.manifest.splits["train"].num_samples == 20


def test_fraction_is_deterministic_and_nested():
    ids = [f"scene{i:04d}_00" for i in range(2000)]
    k10 = {s for s in ids if keep_fraction(s, 0.1)}
    k50 = {s for s in ids if keep_fraction(s, 0.5)}
    assert k10 <= k50 and 150 < len(k10) < 250 and 900 < len(k50) < 1100
    assert k10 != {s for s in ids if keep_fraction(s, 0.1, seed=1)}


def test_exported_scans_build_like_sens_files(sample_source, tmp_path):
    from tests.conftest import script

    export_scan = script("pipelines/reference/scannet_sensordata.py").export_scan

    src = tmp_path / "exported"
    sid = "scene0000_00"
    export_scan(str(sample_source / "scans" / sid / f"{sid}.sens"), str(src / "scans" / sid), frame_skip=2,
                fast_read=True)
    r = build_scannet(cfg(src, tmp_path / "o"))
    ref = build_scannet(cfg(sample_source, tmp_path / "ref"))
    assert r.ok and r.manifest.scenes[sid].model_dump() == ref.manifest.scenes[sid].model_dump()
    got = {s["__key__"]: s for s in wds.WebDataset(str(tmp_path / "o/train/scannet-train-000000.tar"), shardshuffle=False)}
    want = {s["__key__"]: s for s in wds.WebDataset(str(tmp_path / "ref/train/scannet-train-000000.tar"), shardshuffle=False)}
    assert got.keys() == want.keys()
    for k in got:
        assert got[k]["depth.png"] == want[k]["depth.png"]
        mg, mw = json.loads(got[k]["json"]), json.loads(want[k]["json"])
        assert mg["timestamp_color"] is None
        np.testing.assert_allclose(mg["camera_to_world"], mw["camera_to_world"], atol=1e-5)


def test_a_failed_or_killed_overwrite_leaves_the_previous_build_byte_identical(source_copy, sample_source, tmp_path):
    out = tmp_path / "o"
    build_scannet(cfg(source_copy, out))
    (out / "notes.txt").write_text("mine")  # the user's file beside the build
    before = tree_bytes(out)
    # 1. the new build fails (a scene is truncated, --on-error fail)
    sens = source_copy / "scans" / "scene0011_00" / "scene0011_00.sens"
    good = sens.read_bytes()
    sens.write_bytes(good[:1000])
    with pytest.raises(BuildFailed):
        build_scannet(cfg(source_copy, out, frame_skip=3, overwrite=True, on_error="fail"))
    assert tree_bytes(out) == before
    sens.write_bytes(good)
    # 2. the new build is killed mid-way; a rerun resumes it beside OUT, then swaps it in
    cmd = [sys.executable, "-m", "dpr_data.cli", "build-scannet", str(source_copy), str(out), "--frame-skip", "1",
           "--shard-max-samples", "8", "--workers", "1", "--no-progress", "--overwrite"]
    stage = out / ".overwrite"
    killed_at(cmd, "unit:1", 300)  # right after its first scene chunk is staged
    assert stage.is_dir(), "the build finished before it could be killed"
    assert tree_bytes(out) == before
    subprocess.run(cmd, check=True)
    ref = tmp_path / "ref"
    build_scannet(cfg(source_copy, ref, frame_skip=1, shard_max_samples=8))
    got = tree_bytes(out)
    assert got.pop("notes.txt") == b"mine" and got == tree_bytes(ref) and not stage.exists()


@pytest.mark.parametrize("when", ["clearing", "moving", "moving, then other options"])
def test_a_swap_killed_at_any_point_is_finished_by_the_next_run(when, sample_source, tmp_path, monkeypatch):
    import dpr_data.scannet.build as build_module
    import dpr_data.shards.output_dir as output_dir

    out, ref = tmp_path / "o", tmp_path / "ref"
    build_scannet(cfg(sample_source, out, frame_skip=1, shard_max_samples=4))  # many shards: stale ones would show
    build_scannet(cfg(sample_source, ref, frame_skip=3))
    real_replace, real_clear, calls = os.replace, build_module._clear_output, []

    def dying_replace(a, b):
        if ".overwrite" in Path(a).parts and ".overwrite" not in Path(b).parts:  # a move into OUT
            if len(calls) == 2:
                raise KeyboardInterrupt  # as if killed after two files were swapped in
            calls.append(a)
        real_replace(a, b)

    def dying_clear(d):
        (d / "manifest.json").unlink()  # the clear functions remove the manifest first
        raise KeyboardInterrupt

    if when == "clearing":
        monkeypatch.setattr(build_module, "_clear_output", dying_clear)
    else:
        monkeypatch.setattr(output_dir.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        build_scannet(cfg(sample_source, out, frame_skip=3, overwrite=True))
    monkeypatch.setattr(build_module, "_clear_output", real_clear)
    monkeypatch.setattr(output_dir.os, "replace", real_replace)
    if when.endswith("other options"):  # the swap is finished first, then this run's options are judged
        with pytest.raises(OutputError, match="built with other options"):
            build_scannet(cfg(sample_source, out, frame_skip=2))
    else:
        assert build_scannet(cfg(sample_source, out, frame_skip=3, overwrite=True)).manifest.complete
    assert tree_bytes(out) == tree_bytes(ref) and verify(out).ok
    assert not (out / ".overwrite").exists()


def _rename_scene(src: Path, old: str, new: str) -> None:
    os.rename(src / "scans" / old, src / "scans" / new)
    os.rename(src / "scans" / new / f"{old}.sens", src / "scans" / new / f"{new}.sens")


@pytest.mark.parametrize("case", ["no split list", "every frame dropped", "fraction", "every scene failed"])
def test_a_build_that_writes_nothing_fails_with_the_reason_counts(case, source_copy, tmp_path, capsys):
    from dpr_data.cli import main

    args = [str(source_copy), str(tmp_path / "o"), "--frame-skip", "2", "--workers", "1", "--no-progress"]
    if case == "no split list":
        for i, scene in enumerate(sorted(p.name for p in (source_copy / "scans").iterdir())):
            _rename_scene(source_copy, scene, f"scene99{i:02d}_00")
        want = r"2 scene\(s\) found, 2 in no split list"
    elif case == "every frame dropped":
        args += ["--max-invalid-depth", "0"]  # the sample's depth has holes in every frame
        want = r"0 failed, \d+ frame\(s\) read, \d+ dropped for invalid_depth"
    elif case == "fraction":
        args += ["--fraction", "0.001"]
        want = r"2 left out by --fraction 0.001"
    else:
        for sens in (source_copy / "scans").glob("*/*.sens"):
            sens.write_bytes(sens.read_bytes()[:1000])
        want = r"2 failed.*the first failure: .*truncated"
    assert main(["build-scannet", *args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "the build wrote no frames" in err[-1], err
    import re

    assert re.search(want, err[-1]), err[-1]
    assert not (tmp_path / "o" / "index.parquet").exists()


@pytest.mark.parametrize("when", ["starting", "building"])
def test_ctrl_c_with_several_workers_is_one_line_and_the_build_resumes(when, sample_source, tmp_path):
    from tests.conftest import ctrl_c, interruptible

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "dpr_data.cli", "build-scannet", str(sample_source), str(out), "--frame-skip", "1",
           "--shard-max-samples", "8", "--workers", "2", "--no-progress"]
    proc = interruptible(cmd, stdout=subprocess.DEVNULL)
    deadline = time.time() + 60
    # "starting": as soon as the build has begun, while its workers are still importing; "building": mid-build
    while time.time() < deadline and proc.poll() is None and not (
            (out / "manifest.json").exists() if when == "starting" else list((out / STAGING).glob("*/*.json"))):
        time.sleep(0.005)
    rc, err, alive = ctrl_c(proc)
    assert rc == 130 and err == ["dpr-data: error: interrupted; rerun the same command to resume"], err
    assert not alive
    subprocess.run(cmd, check=True, capture_output=True)
    ref = tmp_path / "ref"
    build_scannet(cfg(sample_source, ref, frame_skip=1, shard_max_samples=8))
    assert tree_bytes(out) == tree_bytes(ref)


def test_a_size_spelt_otherwise_is_the_same_option():
    """--size 320X240 is 320x240: the manifest records one spelling, so a rerun is not refused as 'other options'."""
    a, b = (BuildScanNetConfig(source="/src", out="/out", size=s) for s in ("320X240", "320x240"))
    assert a.size == b.size == "320x240" and a.output_config() == b.output_config()


def test_a_rerun_removes_a_killed_writers_temporaries_and_shards_the_build_does_not_list(sample_source, tmp_path):
    """As a build killed mid-write leaves them: a hidden `.NAME.tmp` beside the shards, and a shard of an earlier
    build of the same options that this one no longer writes; the finished rerun holds exactly what it lists."""
    import json

    from dpr_data.shards.manifest import read_manifest
    from dpr_data.shards.verify import verify

    out = tmp_path / "out"
    cfg = BuildScanNetConfig(source=sample_source, out=out, frame_skip=5, workers=1, progress=False)
    build_scannet(cfg)
    (out / "train" / ".scannet-train-000001.tar.tmp").write_bytes(b"half a shard")
    (out / "val" / "scannet-val-000007.tar").write_bytes(b"an earlier build's shard")
    m = json.loads((out / "manifest.json").read_text())
    m["complete"] = False  # as the killed build left it
    (out / "manifest.json").write_text(json.dumps(m))
    build_scannet(cfg)
    listed = {s.path for rec in read_manifest(out).splits.values() for s in rec.shards}
    assert {p.relative_to(out).as_posix() for p in out.rglob("*") if p.parent.name in ("train", "val", "test")} == listed
    assert verify(out).ok
