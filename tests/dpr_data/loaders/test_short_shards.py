"""A shard cut at a sample boundary reads as a whole tar: every reader must know from the manifest how many samples
(and bytes) it holds, name it, count what it lost and never hand out other samples twice to fill the gap."""

from __future__ import annotations

import json
import logging
import shutil
import tarfile

import pytest

from dpr_data.errors import DprDataError
from tests.conftest import MS3_FILE, _converted


@pytest.fixture(scope="module")
def frames(sample_source, tmp_path_factory):
    """The sample at --frame-skip 2 in shards of at most 4 frames (train: 4, 4, 2)."""
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    out = tmp_path_factory.mktemp("short") / "shards"
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=2, shard_max_samples=4, workers=1,
                                     progress=False))
    return out


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """ManiSkill 3's PickCube-v1 replay file converted into shards of at most 40 steps."""
    return _converted(MS3_FILE, tmp_path_factory, "ms3-demos-40", "PickCube-v1", shard_max_samples=40)


def cut_at_sample(shard, k: int) -> int:
    """Truncate a tar at the header of sample k's first member (a member boundary: the rest reads as a valid tar).
    Returns the samples left."""
    keys, offset = [], None
    with tarfile.open(shard) as tar:
        for info in tar:
            key = info.name.split(".", 1)[0]
            if not keys or keys[-1] != key:
                keys.append(key)
                if len(keys) == k + 1:
                    offset = info.offset
                    break
    assert offset is not None, f"{shard} has no sample {k}"
    with open(shard, "r+b") as f:
        f.truncate(offset)
    return k


def copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def shard_records(out, split="train"):
    return json.loads((out / "manifest.json").read_text())["splits"][split]["shards"]


def agree_manifest_with_the_cut(out, path):
    """A manifest whose byte count matches the cut file (as a build that recorded it so would): only reading the
    tar can tell it is short."""
    m = json.loads((out / "manifest.json").read_text())
    for rec in m["splits"]["train"]["shards"]:
        if rec["path"] == path:
            rec["num_bytes"] = (out / path).stat().st_size
    (out / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("k", [0, 1, 3])
def test_pretraining_leaves_a_cut_shard_out_counts_and_names_it_and_repeats_nothing(frames, tmp_path, k, caplog):
    from dpr_data.loaders import pretrain_loader

    out = copy(frames, tmp_path / "s")
    rec = shard_records(out)[1]
    cut_at_sample(out / rec["path"], k)
    for workers in (0, 2):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            L = pretrain_loader(out, "train", batch_size=2, resolution=32, seed=0, num_workers=workers)
            got = [key for b in L for key in b["key"]]
        assert len(got) == len(set(got)) == len(L) * 2, workers
        assert L.errors == rec["num_samples"] and L.left_out == [rec["path"]]
        assert any(rec["path"] in r.getMessage() and "the manifest says" in r.getMessage() for r in caplog.records)
    with pytest.raises(ValueError, match=rec["path"].replace(".", r"\.")):
        pretrain_loader(out, "train", batch_size=2, resolution=32, on_error="raise")


def test_a_cut_the_manifest_agrees_with_is_found_while_reading_and_counted(frames, tmp_path, caplog):
    from dpr_data.loaders import pretrain_loader

    out = copy(frames, tmp_path / "s")
    rec = shard_records(out)[0]
    left = cut_at_sample(out / rec["path"], 2)
    agree_manifest_with_the_cut(out, rec["path"])
    with caplog.at_level(logging.WARNING):
        L = pretrain_loader(out, "train", batch_size=1, resolution=32, seed=0, shuffle=False)
        keys = [k for b in L for k in b["key"]]
    assert len(keys) == len(L) and L.errors == rec["num_samples"] - left and L.left_out == []
    with tarfile.open(out / rec["path"]) as tar:
        kept = {m.name.split(".", 1)[0] for m in tar}
    assert len(kept) == left and all(keys.count(k) == 1 for k in kept)  # the make-up reads the other shards
    assert any(f"ends after {left} samples" in r.getMessage() and rec["path"] in r.getMessage() for r in caplog.records)
    with pytest.raises(ValueError, match=f"ends after {left} samples"):
        [b for b in pretrain_loader(out, "train", batch_size=1, resolution=32, shuffle=False, on_error="raise")]


@pytest.mark.parametrize("where", [0.4, 0.8])
def test_bc_leaves_a_cut_demos_shard_out_and_repeats_no_step(demos, tmp_path, where):
    from dpr_data.loaders import bc_loader

    out = copy(demos, tmp_path / "d")
    rec = shard_records(out)[0]
    cut_at_sample(out / rec["path"], int(rec["num_samples"] * where))
    L = bc_loader(out, "train", batch_size=8, seed=0)
    got = [key for b in L for key in b["key"]]
    assert len(got) == len(set(got)) and L.errors == rec["num_samples"] and L.left_out == [rec["path"]]


def test_every_whole_split_reader_refuses_a_cut_shard_by_name(demos, frames, tmp_path):
    from dpr_data.loaders import demo_trajectories, ray_dataset

    demos = copy(demos, tmp_path / "d")
    rec = shard_records(demos)[0]
    cut_at_sample(demos / rec["path"], rec["num_samples"] // 2)
    with pytest.raises(DprDataError, match=rf"{rec['path']}: \d+ bytes, the manifest says"):
        demo_trajectories(demos, "train")
    with pytest.raises(DprDataError, match=rec["path"]):
        ray_dataset(demos, "train")  # refused before Ray reads the first samples as all there is
    agree_manifest_with_the_cut(demos, rec["path"])
    with pytest.raises(DprDataError, match="ends after"):
        demo_trajectories(demos, "train")
    frames = copy(frames, tmp_path / "s")
    rec = shard_records(frames)[0]
    (frames / rec["path"]).unlink()
    with pytest.raises(DprDataError, match=f"{rec['path']}: missing"):
        ray_dataset(frames, "train")


def test_frame_pairs_never_pair_a_frame_of_a_cut_shard(frames, tmp_path, caplog):
    from dpr_data.loaders import pair_loader

    out = copy(frames, tmp_path / "s")
    rec = shard_records(out)[0]
    cut_at_sample(out / rec["path"], 1)
    with tarfile.open(frames / rec["path"]) as tar:
        lost = {m.name.split(".", 1)[0] for m in tar}
    with caplog.at_level(logging.WARNING):
        L = pair_loader(out, "train", batch_size=1, resolution=32, overlap=(0.0, 1.0))
    assert L.left_out == [rec["path"]] and any(rec["path"] in r.getMessage() for r in caplog.records)
    assert L.errors == rec["num_samples"]  # each of its frames an anchor lost
    pairs = [(a, b) for batch in L for a, b in zip(batch["key1"], batch["key2"])]
    assert pairs and not {k for p in pairs for k in p} & lost


def test_a_store_that_gives_no_sizes_is_read_and_a_cut_is_still_found(frames, tmp_path):
    """An HTTP server without Content-Length: fsspec's size() is None, so the size check cannot act; the shards are
    read and a cut one is named while reading (ShortShard), never a TypeError."""
    import fsspec
    from fsspec.implementations.local import LocalFileSystem

    from dpr_data.loaders import pretrain_loader

    class Sizeless(LocalFileSystem):
        protocol = "sizeless"

        def size(self, path):
            self.info(path)  # a missing file is still FileNotFoundError
            return None

    fsspec.register_implementation("sizeless", Sizeless, clobber=True)
    out = copy(frames, tmp_path / "s")
    rec = shard_records(out)[0]
    left = cut_at_sample(out / rec["path"], 2)
    L = pretrain_loader(f"sizeless://{out}", "train", batch_size=1, resolution=32, seed=0, shuffle=False)
    keys = [k for b in L for k in b["key"]]
    assert L.left_out == [] and L.errors == rec["num_samples"] - left and len(keys) == len(L)


def test_a_mid_epoch_resume_over_other_left_out_shards_is_refused(frames, tmp_path):
    """The plan of an epoch permutes the shards that are read: a shard lost (or restored) since the state was taken
    would put other samples in the batches already seen."""
    from dpr_data.loaders import pretrain_loader

    out = copy(frames, tmp_path / "s")
    L = pretrain_loader(out, "train", batch_size=1, resolution=32, seed=0)
    it = iter(L)
    next(it), next(it)
    state = L.state_dict()
    assert state["batches_done"] == 2 and state["left_out"] == []
    rec = shard_records(out)[1]
    (out / rec["path"]).unlink()
    again = pretrain_loader(out, "train", batch_size=1, resolution=32, seed=0)
    with pytest.raises(ValueError, match=r"mid-epoch with the shards none left out \(missing or cut\), now "
                                         rf"\['{rec['path']}'\]"):
        again.load_state_dict(state)
    again.load_state_dict({**state, "batches_done": 0, "epoch": 1})  # at an epoch boundary: a new plan is fine
    with pytest.raises(ValueError, match="not a loader's"):
        again.load_state_dict({"epoch": "1"})
