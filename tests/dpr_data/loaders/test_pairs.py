"""The frame-pair stream (Pri3D) on the built-in sample: planning, matches, DDP split, resume, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from dpr_data.errors import DprDataError
from dpr_data.loaders.pairs import epoch_pairs, match_cells, pair_loader


@pytest.fixture(scope="module")
def shards(shards_skip2):
    return shards_skip2  # 10 train frames, shared (tests/conftest.py)


def keys(loader):
    return [(a, b) for batch in loader for a, b in zip(batch["key1"], batch["key2"])]


def test_pairs_are_two_frames_of_one_scene_that_really_overlap(shards):
    L = pair_loader(shards, "train", batch_size=4, resolution=64, seed=0)
    pairs, overlaps, matched = [], [], []
    for b in L:
        assert b["view1"].shape == (4, 3, 64, 64) and b["cell_match"].shape == (4, 4)
        pairs += list(zip(b["key1"], b["key2"]))
        overlaps += b["overlap"].tolist()
        matched += (b["cell_match"] >= 0).sum(1).tolist()
    assert all(a.split("/")[0] == b.split("/")[0] and a != b for a, b in pairs)
    assert len(pairs) == len(L) * 4 == 4 * (len(L.plan.partners) // 4)
    # planned from poses alone, checked on the decoded depths: most pairs overlap as asked
    assert np.median(overlaps) > 0.2 and np.mean(np.array(overlaps) > 0.1) > 0.75, overlaps
    assert np.mean(matched) > 1
    assert keys(pair_loader(shards, "train", batch_size=4, resolution=64, seed=0)) == pairs  # deterministic
    assert keys(pair_loader(shards, "train", batch_size=4, resolution=64, seed=1)) != pairs


def test_match_cells_follow_the_crops_and_flips():
    ys, xs = np.mgrid[0:96, 0:128]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    box = (0, 0, 128, 96)
    same = match_cells(p, p, (box, False), (box, False), 64)  # the same view of the same pixels: cell i -> cell i
    assert (same == np.arange(4)).all() if len(same) == 4 else (same == np.arange(len(same))).all()
    flipped = match_cells(p, p, (box, False), (box, True), 64)
    # view 2 is the mirror image: cell (r, c) of view 1 (centre u = 32 c + 0.5) shows view-2 position 64 - u,
    # which lies in the window of cell round((63.5 - 32 c - 0.5) / 32)
    # which lies in the window of cell round((63.5 - 32 c - 0.5) / 32): both columns land in view-2 column 1
    # (the cells are not symmetric about the middle), which goes to one of them only (one-to-one)
    for r in range(2):
        got = [flipped[r * 2 + c] for c in range(2)]
        for c in range(2):
            want = int(np.clip(np.floor((64 - (32 * c + 0.5) - 0.5) / 32 + 0.5), 0, 1))
            assert got[c] in (-1, r * 2 + want)
        assert sorted(got) == [-1, r * 2 + 1]
    shifted = match_cells(p, p + [32 * 128 / 64, 0], (box, False), (box, False), 64)  # one view cell to the right
    # cell 1's centre lands outside view 2; the matches of cell 1 that stay inside are in view 2's cell 1 too, which
    # cell 0 holds by a nearer match: one-to-one, so cell 1 has none
    assert shifted[0] == 1 and shifted[2] == 3 and shifted[1] == -1 and shifted[3] == -1
    uniq = [c for c in shifted if c >= 0]
    assert len(uniq) == len(set(uniq))


def test_ranks_split_the_pairs_and_a_resumed_loader_continues_exactly(shards):
    kw = dict(batch_size=2, resolution=64, seed=3)
    r0 = keys(pair_loader(shards, "train", rank=0, world_size=2, **kw))
    r1 = keys(pair_loader(shards, "train", rank=1, world_size=2, **kw))
    assert len(r0) == len(r1) > 0 and not set(r0) & set(r1)
    full = pair_loader(shards, "train", num_workers=2, **kw)
    ref = keys(full)
    part = pair_loader(shards, "train", num_workers=2, **kw)
    got = []
    for i, b in enumerate(part):
        got += list(zip(b["key1"], b["key2"]))
        if i == 2:
            break
    state = part.state_dict()
    resumed = pair_loader(shards, "train", num_workers=2, **kw)
    resumed.load_state_dict(state)
    assert got + keys(resumed) == ref
    plan = full.plan
    assert set(ref) <= {(plan.frames[a].key, plan.frames[b].key) for a, b in epoch_pairs(plan, 3, 0)}


def test_bad_input_is_one_line_or_skipped_and_named(shards, tmp_path, caplog):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    # estimates are multiples of 1/64: none lies in (0.1%, 1%)
    with pytest.raises(DprDataError, match=r"no frame pair overlapping by 0%-1% \(scene0000_00: no two of its"):
        pair_loader(shards, "train", batch_size=2, overlap=(0.001, 0.01))
    one = tmp_path / "one"
    shutil.copytree(shards, one)
    rows = pq.read_table(one / "index.parquet").to_pylist()
    next(r for r in rows if r["split"] == "train")["scene"] = "scene0999_00"  # a scene of a single frame
    pq.write_table(pa.Table.from_pylist(rows), one / "index.parquet")
    L = pair_loader(one, "train", batch_size=2)
    assert L.plan.skipped == {"scene0999_00": "a single frame"} and len(L) > 0
    assert "scene scene0999_00 gives no frame pair (a single frame)" in caplog.text
    pq.write_table(pa.Table.from_pylist(rows).drop(["camera_to_world"]), one / "index.parquet")
    with pytest.raises(DprDataError, match="has no camera_to_world column"):
        pair_loader(one, "train", batch_size=2)


def test_batched_overlap_estimates_equal_frustum_overlap():
    """What planning uses (_overlaps: every pair of a scene at once, in row blocks) against the one-pair
    estimate of geometry.frustum_overlap, on poses looking around a room (overlaps from none to whole)."""
    from dpr_data.geometry import frustum_overlap
    from dpr_data.loaders.pairs import _overlaps

    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    poses = []
    for yaw in np.linspace(0, 2 * np.pi, 7, endpoint=False):  # 60 degrees apart: neighbours overlap partly
        c, s = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        T[:3, 3] = [0.3 * c, 0.1, 0.2 * s]
        poses.append(T)
    poses.append(poses[0] @ np.diag([1.0, 1, 1, 1]))  # the same pose twice: overlap 1
    poses, depths = np.array(poses), np.linspace(1.0, 3.0, len(poses))
    got = _overlaps(K, (320, 240), poses, depths, grid=8, block=3)  # blocks smaller than n, uneven
    want = np.array([[frustum_overlap(K, poses[a], (320, 240), depths[a], K, poses[b], (320, 240), grid=8)
                      for b in range(len(poses))] for a in range(len(poses))])
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert got[0, -1] == 1 and got[0, 3] == 0 and 0 < got[0, 1] < 1  # the range the test is meant to span


def test_a_scenes_frames_are_decoded_once_and_dropped_after_their_last_pair(monkeypatch):
    from dpr_data.loaders import pairs as mod
    from dpr_data.shards.decode import DecodeError

    calls = []

    def decode(members):
        calls.append(members)
        return (members, np.zeros(10, np.uint8))  # 10 bytes a frame

    pairs = [(0, 1), (1, 2), (0, 2), (3, 0)]
    raw = {0: "a", 1: "b", 2: "c", 3: DecodeError("damaged")}
    d = mod._Decoded(pairs)
    for a, b in pairs[:3]:
        assert d.get(a, raw, decode)[0] == raw[a] and d.get(b, raw, decode)[0] == raw[b]
    with pytest.raises(DecodeError, match="damaged"):
        d.get(3, raw, decode)
    assert d.get(0, raw, decode)[0] == "a"
    assert calls == ["a", "b", "c"] and d.kept == {}  # each once; nothing kept after its last use
    monkeypatch.setattr(mod, "DECODED_BYTES", 15)  # room for one frame
    calls.clear()
    d = mod._Decoded(pairs[:3])
    for a, b in pairs[:3]:
        d.get(a, raw, decode), d.get(b, raw, decode)
        assert len(d.kept) <= 1 and d.bytes == 10 * len(d.kept)
    assert calls == ["a", "b", "c", "a"]  # the cap: frame 0 went first (least recently used) and is decoded again
