"""The BC stream over shards converted from ManiSkill's own file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dpr_data.loaders import bc_loader
from tests.conftest import FIXTURES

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
