"""The BC stream over shards converted from ManiSkill's own file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dpr_data.loaders import bc_loader
from tests.conftest import FIXTURES, keep_sizes_in_manifest

MS2 = FIXTURES / "maniskill2" / "PickCube-v0.rgbd.pd_ee_delta_pose.h5"


@pytest.fixture(scope="module")
def task_dir(ms2_demos):
    return ms2_demos


def test_batches_stack_views_split_proprio_and_normalise(task_dir):
    L = bc_loader(task_dir, "train", batch_size=8, normalize=True)
    b = next(iter(L))
    assert b["images"].shape == (8, 3, 256, 128)  # base over hand
    assert set(b["proprio"]) >= {"joint_pos", "tcp_to_goal", "base_pose"} and b["proprio"]["joint_pos"].shape == (8, 7)
    raw = next(iter(bc_loader(task_dir, "train", batch_size=8, normalize=False)))
    stats = json.loads((task_dir / "stats.json").read_text())
    mean, std = np.array(stats["action"]["mean"]), np.array(stats["action"]["std"])
    np.testing.assert_allclose(b["action"].numpy(), (raw["action"].numpy() - mean) / std, rtol=1e-4, atol=1e-5)
    back = L.transform.unnormalize_action(b["action"])
    torch.testing.assert_close(back, raw["action"], rtol=1e-4, atol=1e-5)
    # the train split's normalised actions have mean ~0 over the whole epoch
    acts = torch.cat([x["action"] for x in bc_loader(task_dir, "train", batch_size=16, normalize=True, shuffle=False)])
    assert acts.mean(0).abs().max() < 0.3


def test_split_selects_and_splits_are_disjoint(task_dir):
    val = {k.split("/")[0] for b in bc_loader(task_dir, "val", batch_size=4) for k in b["key"]}
    train = {k.split("/")[0] for b in bc_loader(task_dir, "train", batch_size=4) for k in b["key"]}
    assert val and train and not val & train


def test_a_file_url_reads_like_the_folder(task_dir):
    local = next(iter(bc_loader(task_dir, "train", batch_size=8, shuffle=False)))
    url = next(iter(bc_loader(f"file://{task_dir}", "train", batch_size=8, shuffle=False)))
    assert url["key"] == local["key"]
    torch.testing.assert_close(url["action"], local["action"])  # stats.json read through fsspec too
    torch.testing.assert_close(url["images"], local["images"])


def test_a_damaged_demos_shard_is_skipped_and_counted_alike_for_any_worker_count(task_dir, tmp_path):
    """The BC stream follows the shard stream's policy: a truncated member is made up for, counted once."""
    import shutil

    from dpr_data.shards.writer import TarFileWriter, iter_tar_samples

    out = tmp_path / "demos"
    shutil.copytree(task_dir, out)
    shard = sorted((out / "train").glob("*.tar"))[0]
    samples = list(iter_tar_samples(shard))
    w = TarFileWriter(shard)
    for i, (k, m) in enumerate(samples):
        w.add(k, {**m, "action.npy": m["action.npy"][:20]} if i % 10 == 3 else m)  # a truncated .npy
    w.close()
    keep_sizes_in_manifest(out)
    bad = sum(1 for i in range(len(samples)) if i % 10 == 3)
    for workers in (0, 2):
        L = bc_loader(out, batch_size=8, shuffle=False, num_workers=workers)
        n = sum(len(b["action"]) for b in L)
        assert n == len(L) * 8 and L.errors == bad, workers


@pytest.fixture(scope="module")
def rgbd_dir(tmp_path_factory):
    """ManiSkill 2's PickCube-v0 file converted with its depth."""
    from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos

    if not MS2.exists():
        pytest.skip(f"fixture missing: {MS2}")
    out = tmp_path_factory.mktemp("rgbd")
    convert_demos(ConvertDemosConfig(file=MS2, out=out, depth=True, progress=False))
    return out / "PickCube-v0"


def test_demos_depth_as_zstd_holds_the_same_values_for_every_reader(rgbd_dir, tmp_path, monkeypatch):
    """convert-demos --depth --depth-codec zstd: <cam>.depth.npy.zst members; the BC loader gives the PNG build's
    batches bit for bit; verify and the card read it (the card's snippet decodes it, run here); a rerun with the
    other coding is refused by name; the option without --depth is one line."""
    import runpy

    from dpr_data.cards.card import write_card
    from dpr_data.errors import ConfigError, OutputError
    from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos
    from dpr_data.shards.preview import write_preview
    from dpr_data.shards.verify import verify
    from dpr_data.shards.writer import iter_tar_samples

    out = tmp_path / "z"
    convert_demos(ConvertDemosConfig(file=MS2, out=out, depth=True, depth_codec="zstd", progress=False))
    task = out / "PickCube-v0"
    shard = sorted((task / "train").glob("*.tar"))[0]
    _, members = next(iter(iter_tar_samples(shard)))
    assert {"base_camera.depth.npy.zst", "hand_camera.depth.npy.zst"} <= set(members)
    assert not any(k.endswith("depth.png") for k in members)
    for kw in (dict(depth=True), dict(depth=True, shift=4, seed=3)):
        want = next(iter(bc_loader(rgbd_dir, "train", batch_size=8, shuffle=False, **kw)))
        got = next(iter(bc_loader(task, "train", batch_size=8, shuffle=False, **kw)))
        assert got["key"] == want["key"] and torch.equal(got["images"], want["images"])
    assert verify(task).ok
    write_preview(task, tmp_path / "preview.png")
    card = write_card(task).read_text()
    assert "zstandard.decompress" in card and "base_camera_depth = np.load" in card
    snippet = card.split("With plain `webdataset`")[1].split("```python")[1].split("```")[0]
    monkeypatch.chdir(task)  # the card's URLs are relative to the dataset's folder
    ns = runpy.run_path(str(_write(tmp_path / "snippet.py", snippet.replace("for sample in", "for sample in list(")
                                   .replace("shardshuffle=False):", "shardshuffle=False))[:1]:"))))
    assert ns["base_camera_depth"].dtype == np.uint16 and ns["base_camera_depth"].shape == (128, 128)
    with pytest.raises(OutputError, match="depth_codec: 'zstd' -> 'png' \\(the default\\)"):
        convert_demos(ConvertDemosConfig(file=MS2, out=out, depth=True, progress=False))
    with pytest.raises(ConfigError, match="--depth-codec zstd codes the stored depth: add --depth"):
        ConvertDemosConfig(file=MS2, out=out, depth_codec="zstd")


def _write(path, text):
    path.write_text(text)
    return path


def test_random_shift_moves_each_view_alone_and_its_depth_with_it(rgbd_dir):
    from dpr_data.loaders.bc import random_shift

    task_dir = rgbd_dir

    view = np.arange(6 * 5 * 3, dtype=np.uint8).reshape(6, 5, 3)
    np.testing.assert_array_equal(random_shift(view, 2, 2, 2), view)  # the middle offset: no shift
    moved = random_shift(view, 2, 0, 4)  # 2 px down, 2 px left: the top rows repeat the edge
    np.testing.assert_array_equal(moved[2:, :3], view[:4, 2:])
    np.testing.assert_array_equal(moved[0], moved[2])
    plain = bc_loader(task_dir, "train", batch_size=8, shuffle=False, depth=True)
    a, b = (next(iter(bc_loader(task_dir, "train", batch_size=8, shuffle=False, depth=True, shift=4, seed=s)))
            for s in (0, 0))
    ref = next(iter(plain))
    torch.testing.assert_close(a["images"], b["images"])  # the shift is drawn from the loader's seed
    assert a["key"] == ref["key"] and not torch.equal(a["images"], ref["images"])
    for k in ("action", "goal"):
        torch.testing.assert_close(a[k], ref[k])  # only pixels move
    # each view (base over hand, RGB and depth) was cropped from its own padded copy of the unshifted one
    h = ref["images"].shape[2] // 2
    for i in range(8):
        for top in (0, h):
            got, src = a["images"][i, :, top:top + h].numpy(), ref["images"][i, :, top:top + h].numpy()
            padded = np.pad(src, ((0, 0), (4, 4), (4, 4)), mode="edge")
            hits = [(dy, dx) for dy in range(9) for dx in range(9)
                    if np.array_equal(padded[:, dy:dy + h, dx:dx + src.shape[2]], got)]
            assert hits, (i, top)  # RGB and depth found at one offset together
    with pytest.raises(ValueError, match="shift"):
        bc_loader(task_dir, "train", batch_size=8, shift=-1)


def _table(task_dir, split="train"):
    """A FeatureTable of the split's state (read through the stream) and stand-in features (a number per sample)."""
    from dpr_data.loaders import FeatureTable

    L = bc_loader(task_dir, split, batch_size=1, normalize=False, shuffle=False)
    rows = list(L)
    keys = [b["key"][0] for b in rows]
    proprio = np.concatenate([torch.cat(list(b["proprio"].values()), 1).numpy() for b in rows])
    goal = np.concatenate([b["goal"].numpy() for b in rows])
    action = np.concatenate([b["action"].numpy() for b in rows])
    feats = np.arange(len(keys), dtype=np.float32)[:, None, None, None] * np.ones((1, 2, 1, 1), np.float32)
    return FeatureTable(keys, feats, proprio, goal, action, shards=L.shards)


@pytest.mark.parametrize("workers", [0, 2])
def test_a_feature_table_streams_the_same_samples_in_the_same_order_as_the_shards(task_dir, workers):
    table = _table(task_dir)
    for seed, epoch in ((0, 0), (3, 1)):
        plain = bc_loader(task_dir, "train", batch_size=4, seed=seed, num_workers=workers)
        cached = bc_loader(task_dir, "train", batch_size=4, seed=seed, num_workers=workers, features=table)
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        a, b = list(plain), list(cached)
        assert [x["key"] for x in a] == [x["key"] for x in b] and len(a) == len(plain)
        for x, y in zip(a, b):
            assert "images" not in y and y["features"].shape == (4, 2, 1, 1)
            assert [int(v) for v in y["features"][:, 0, 0, 0]] == [table.index[k] for k in y["key"]]
            for k in ("goal", "action"):
                torch.testing.assert_close(x[k], y[k])  # normalised alike
            for g in x["proprio"]:
                torch.testing.assert_close(x["proprio"][g], y["proprio"][g])


def test_a_feature_table_that_does_not_fit_its_split_is_one_error(task_dir):
    from dpr_data.errors import DprDataError
    from dpr_data.loaders import FeatureTable

    t = _table(task_dir)
    with pytest.raises(DprDataError, match=r"keys, but \d+ features"):
        FeatureTable(t.keys, t.features[:-1], t.proprio, t.goal, t.action, shards=[("x", len(t))])
    with pytest.raises(DprDataError, match="appears twice"):
        FeatureTable(t.keys[:-1] + t.keys[:1], t.features, t.proprio, t.goal, t.action, shards=[("x", len(t))])
    val = _table(task_dir, "val")  # another split's table: its shards are not this split's
    with pytest.raises(DprDataError, match="holds no shard"):
        next(iter(bc_loader(task_dir, "train", batch_size=2, features=val, on_error="raise")))
