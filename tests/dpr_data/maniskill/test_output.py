"""Staged trajectory records name their files beside themselves, so a rerun from another working directory (or of
a staging folder moved whole) packs exactly those files, and never files a record points at elsewhere."""

from __future__ import annotations

import json

from dpr_data.maniskill.output import StagedTrajectory, load_staged


def _record(tmp_path, tar: str, arrays: str) -> StagedTrajectory:
    return StagedTrajectory(trajectory=3, seed=7, length=2, success=True, ret=None, source="x.h5", tar=tar,
                            arrays=arrays, layout={})


def test_a_record_names_its_files_and_finds_them_beside_itself(tmp_path, monkeypatch):
    staging = tmp_path / "out" / "PickCube-v1" / ".staging"
    staging.mkdir(parents=True)
    for name in ("traj-000003.tar", "traj-000003.npz"):
        (staging / name).write_bytes(b"x")
    monkeypatch.chdir(tmp_path)  # staged with a relative --out
    st = _record(tmp_path, "out/PickCube-v1/.staging/traj-000003.tar", "out/PickCube-v1/.staging/traj-000003.npz")
    assert st.to_json()["tar"] == "traj-000003.tar" and st.to_json()["arrays"] == "traj-000003.npz"
    (staging / "traj-000003.json").write_text(json.dumps(st.to_json()))
    monkeypatch.chdir("/")  # the rerun, from elsewhere
    got = load_staged(staging / "traj-000003.json")
    assert got is not None and got.tar == str(staging / "traj-000003.tar")
    assert got.arrays == str(staging / "traj-000003.npz")


def test_a_record_pointing_elsewhere_is_read_beside_itself_and_one_without_its_files_is_none(tmp_path):
    staging, other = tmp_path / "staging", tmp_path / "other-build" / ".staging"
    staging.mkdir()
    other.mkdir(parents=True)
    for folder in (staging, other):
        (folder / "traj-000003.tar").write_bytes(b"x")
        (folder / "traj-000003.npz").write_bytes(b"x")
    rec = {**_record(tmp_path, "", "").to_json(), "tar": str(other / "traj-000003.tar"),
           "arrays": str(other / "traj-000003.npz")}  # as an older build wrote them
    (staging / "traj-000003.json").write_text(json.dumps(rec))
    got = load_staged(staging / "traj-000003.json")
    assert got.tar == str(staging / "traj-000003.tar") and got.arrays == str(staging / "traj-000003.npz")
    (staging / "traj-000003.npz").unlink()
    assert load_staged(staging / "traj-000003.json") is None  # staged again
