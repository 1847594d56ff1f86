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
