"""The loaders' public functions refuse a build of another kind with one line, before reading any shard."""

from __future__ import annotations

import pytest

from dpr_data.loaders import DataError, OnlineObservations, bc_loader, demo_trajectories, pretrain_loader
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig


@pytest.fixture(scope="module")
def scannet(sample_source, tmp_path_factory):
    out = tmp_path_factory.mktemp("kinds") / "scannet"
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, progress=False))
    return out


def test_demos_loaders_refuse_scannet_shards(scannet):
    for load in (lambda p: bc_loader(p, batch_size=2), lambda p: bc_loader(p, "val", batch_size=1, normalize=False),
                 lambda p: demo_trajectories(p, "train"), OnlineObservations):
        with pytest.raises(DataError, match=r"holds ScanNet shards \(dpr-data build-scannet\), not ManiSkill demos"):
            load(scannet)


def test_pretrain_loader_refuses_demos_and_foreign_kinds(ms3_demos, scannet, tmp_path):
    for kw in ({}, {"augment": "device"}):
        with pytest.raises(DataError, match=r"holds ManiSkill demos .*, not ScanNet shards"):
            pretrain_loader(ms3_demos, batch_size=2, **kw)
    import json
    import shutil

    other = tmp_path / "other"
    shutil.copytree(scannet, other)
    m = json.loads((other / "manifest.json").read_text())
    m["kind"] = "someone-elses"
    (other / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match=r"holds a 'someone-elses' build, not ScanNet shards"):
        pretrain_loader(other, batch_size=2)
    assert pretrain_loader(scannet, batch_size=2).manifest.kind == "scannet"
