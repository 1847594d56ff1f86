"""OnlineObservations: the live env seen through the shards' transform; evaluation seeds."""

from __future__ import annotations

import numpy as np
import pytest
import webdataset as wds

from dpr_data.loaders import OnlineObservations
from dpr_data.shards.decode import decode_member
from dpr_data.shards.manifest import read_manifest


@pytest.fixture(scope="module")
def demos(ms3_demos):
    return ms3_demos


def first_step(demos, trajectory: int) -> dict:
    m = read_manifest(demos)
    urls = [str(demos / s.path) for r in m.splits.values() for s in r.shards]
    return next(s for s in wds.WebDataset(urls, shardshuffle=False) if s["__key__"] == f"{trajectory:06d}/0000")


def test_reset_from_a_demo_seed_reproduces_its_first_observation(demos):
    import pyarrow.parquet as pq

    obs = OnlineObservations(demos)
    index = pq.read_table(demos / "index.parquet").to_pylist()
    row = index[0]
    env = obs.make_env(5)
    try:
        raw, _ = env.reset(seed=row["seed"], options={"reconfigure": True})
        views, flat, goal, _ = obs.arrays(raw, env)
        batch = obs.batch(raw, env)
    finally:
        env.close()
    sample = first_step(demos, row["trajectory"])
    np.testing.assert_allclose(flat[0], decode_member("npy", sample["proprio.npy"]), atol=1e-4)
    np.testing.assert_allclose(goal[0], decode_member("npy", sample["goal.npy"]), atol=1e-5)
    # the same transform as the shards: identical tensors for identical arrays
    members = {k: v for k, v in sample.items() if not k.startswith("__")}
    ref = obs.transform(sample["__key__"], members, np.random.default_rng(0))
    for k in ref["proprio"]:
        np.testing.assert_allclose(batch["proprio"][k][0].numpy(), ref["proprio"][k], atol=1e-3)
    assert batch["images"].shape == (1, 3, 128, 128) == (1, *ref["images"].shape)
    # the picture: same scene, same camera (ManiSkill's replay used the plain panda; we add a wrist camera)
    img = decode_member("png", sample["base_camera.png"]).astype(np.float32)
    assert np.abs(views[0][0].astype(np.float32) - img).mean() < 8.0


def test_eval_seeds_never_coincide_with_demo_seeds(demos, monkeypatch):
    obs = OnlineObservations(demos)
    seeds = obs.eval_seeds(20)
    assert len(set(seeds)) == 20 and not set(seeds) & obs.dataset_seeds
    assert obs.eval_seeds(20) == seeds and obs.eval_seeds(5, base=1) != seeds[:5]
    # a dataset that happens to hold the first candidate: it is skipped, the rest shift up
    monkeypatch.setattr(OnlineObservations, "dataset_seeds", property(lambda self: {seeds[0]}))
    assert obs.eval_seeds(19) == seeds[1:]


def test_actions_are_unnormalised_and_clipped(demos):
    import torch

    obs = OnlineObservations(demos)
    mean, std = obs.transform.action_norm
    np.testing.assert_allclose(obs.action(torch.zeros(2, 7)), np.stack([mean, mean]), rtol=1e-6)
    obs.low, obs.high = -np.ones(7, np.float32), np.ones(7, np.float32)
    assert obs.action(torch.full((1, 7), 1e3)).max() == 1.0


def test_not_demos_is_one_clear_error(tmp_path, sample_source):
    from dpr_data.errors import DprDataError
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    build_scannet(BuildScanNetConfig(source=sample_source, out=tmp_path / "s", progress=False))
    with pytest.raises(DprDataError, match="not ManiSkill demos"):
        OnlineObservations(tmp_path / "s")


def test_the_evaluators_first_observation_from_a_demo_seed_is_that_demos_first_sample(pickcube):
    """Our own recording (two cameras, the wrist camera robot): a reset from each demo's seed gives its first
    recorded sample through the loader's transform: both views in the recorded order and pixel for pixel (the shards
    hold PNG, lossless), proprioception and goal exact."""
    import pyarrow.parquet as pq

    from dpr_data.loaders import bc_loader

    demos, manifest = pickcube
    obs = OnlineObservations(demos)
    assert obs.transform.cameras == list(manifest.model_extra["cameras"]) == ["base_camera", "hand_camera"]
    loader = bc_loader(demos, "train", batch_size=1, shuffle=False)
    firsts = {b["key"][0].split("/")[0]: b for b in loader if b["key"][0].endswith("/0000")}
    rows = {f"{r['trajectory']:06d}": r for r in pq.read_table(demos / "index.parquet").to_pylist()}
    assert firsts and set(firsts) <= set(rows)
    env = obs.make_env()
    try:
        for traj, recorded in firsts.items():
            raw, _ = env.reset(seed=rows[traj]["seed"], options={"reconfigure": True})
            live = obs.batch(raw, env)
            sample = first_step(demos, int(traj))
            for cam, view in zip(obs.transform.cameras, live["frames"][0]):  # the camera order of the shards
                np.testing.assert_array_equal(view, decode_member("png", sample[f"{cam}.png"]), err_msg=f"{traj} {cam}")
            np.testing.assert_array_equal(live["images"].numpy(), recorded["images"].numpy())
            for k in recorded["proprio"]:
                np.testing.assert_array_equal(live["proprio"][k].numpy(), recorded["proprio"][k].numpy(), err_msg=k)
            np.testing.assert_array_equal(live["goal"].numpy(), recorded["goal"].numpy())
    finally:
        env.close()
