"""Checkpoint folders: atomic saves, the `last` link, and --keep-checkpoints counting right from the first save."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from dpr_models.checkpoint import link, load_checkpoint, prune_checkpoints, save_checkpoint


def _save(ckpts, step, model, opt):
    save_checkpoint(ckpts / f"{step:08d}", model, model, opt, {"step": step}, {"step": step})


def _folders(ckpts):
    return sorted(d.name for d in ckpts.iterdir() if d.is_dir() and not d.is_symlink() and not d.name.startswith("."))


@pytest.mark.parametrize("keep", [1, 2, 3, 5])
def test_keep_n_counts_after_every_save_and_across_a_resume(keep, tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    ckpts = tmp_path / "checkpoints"
    for step in range(1, 5):
        _save(ckpts, step, model, opt)
        prune_checkpoints(ckpts, keep)
        assert _folders(ckpts) == [f"{s:08d}" for s in range(max(1, step - keep + 1), step + 1)], step
        assert os.readlink(ckpts / "last") == f"{step:08d}"
    # a resume from `last` with another N: its own start survives until N newer ones exist
    start = os.readlink(ckpts / "last")
    assert load_checkpoint(ckpts / "last", model, opt)["step"] == 4
    _save(ckpts, 5, model, opt)
    prune_checkpoints(ckpts, keep + 1)
    assert start in _folders(ckpts) and len(_folders(ckpts)) == min(keep + 1, 5)


def test_none_keeps_all_zero_keeps_only_linked_and_steps_past_the_padding_sort_last(tmp_path):
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    ckpts = tmp_path / "checkpoints"
    for step in (99999998, 99999999, 100000000):
        _save(ckpts, step, model, opt)
    (ckpts / ".00000007.tmp").mkdir()  # a save in progress is never touched
    prune_checkpoints(ckpts, None)
    assert len(_folders(ckpts)) == 3
    prune_checkpoints(ckpts, 2)
    assert _folders(ckpts) == ["100000000", "99999999"]
    link(ckpts, "best", "99999999")
    prune_checkpoints(ckpts, 0, linked=("last", "best"))
    assert _folders(ckpts) == ["100000000", "99999999"] and (ckpts / ".00000007.tmp").is_dir()
    prune_checkpoints(ckpts, 0, linked=("last",))
    assert _folders(ckpts) == ["100000000"]


def test_location_names_one_place_one_way(tmp_path, monkeypatch):
    from dpr_data.loaders import location

    (tmp_path / "data").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    same = [tmp_path / "data", "data", "./data/", "alias", f"{tmp_path}/x/../data", f"file://{tmp_path}/data"]
    assert {location(p) for p in same} == {str((tmp_path / "data").resolve())}
    assert location("data") != location("other")
    assert location("s3://bucket/shards/") == location("S3://bucket/shards") == "s3://bucket/shards"
    assert location("s3://bucket//shards") != location("s3://bucket/shards")  # distinct keys in an object store
    assert location("s3://bucket/shards") != location("gs://bucket/shards") != location("s3://bucket/other")


def test_resume_mismatch_compares_places_and_keeps_refusing_another_folder(tmp_path, monkeypatch):
    from dpr_models.checkpoint import resume_mismatch

    (tmp_path / "d").mkdir()
    monkeypatch.chdir(tmp_path)
    saved = {"data": str(tmp_path / "d"), "out": "/old/place", "lr": 0.1, "progress": True}
    assert resume_mismatch(saved, {**saved, "data": "d", "out": "elsewhere", "progress": False}, ("progress",),
                           paths=("data",)) == []
    assert resume_mismatch(saved, {**saved, "data": "e"}, paths=("data",)) == [f"--data e (the run has {tmp_path / 'd'})"]
    assert resume_mismatch(saved, {**saved, "lr": 0.2}) == ["--lr 0.2 (the run has 0.1)"]


def test_an_evaluation_names_a_runs_checkpoint_relative_to_the_run():
    from dpr_models.checkpoint import shown_checkpoint

    assert shown_checkpoint(Path("/data/runs/r1/checkpoints/000130")) == "checkpoints/000130"
    assert shown_checkpoint(Path("experts/PickCube-v1/checkpoints/best")) == "checkpoints/best"
    assert shown_checkpoint(Path("/data/loose-checkpoint")) == "/data/loose-checkpoint"  # in no run folder
    run = Path("/data/runs/r1/checkpoints/000130")
    assert shown_checkpoint(run, Path("/data/runs/r1/eval-heldout.json")) == "checkpoints/000130"  # beside the run
    assert shown_checkpoint(run, Path("/data/results/r1.json")) == str(run)  # elsewhere: which run it was
