"""An unfinished build (its manifest says complete: false) is named as such by every loader, not by a symptom."""

from __future__ import annotations

import json
import shutil

import pytest

from dpr_data.errors import DprDataError


def unfinished(src, dst):
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m["complete"] = False
    m["splits"] = {}  # as a build that stopped before its shards were packed leaves it
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def test_every_loader_names_an_unfinished_build(shards_skip2, ms3_demos, tmp_path):
    from dpr_data.loaders import bc_loader, demo_trajectories, pair_loader, pretrain_loader, ray_dataset

    frames, demos = unfinished(shards_skip2, tmp_path / "f"), unfinished(ms3_demos, tmp_path / "d")
    for read in (lambda: pretrain_loader(frames, "train", batch_size=1, resolution=32),
                 lambda: pair_loader(frames, "train", batch_size=1, resolution=32),
                 lambda: ray_dataset(frames, "train"),
                 lambda: bc_loader(demos, "train", batch_size=1),
                 lambda: demo_trajectories(demos, "train")):
        with pytest.raises(DprDataError, match="an unfinished build .*rerun the command that made it"):
            read()
