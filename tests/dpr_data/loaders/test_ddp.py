"""Two ranks over gloo on the CPU: equal batch counts, disjoint samples, no hang."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from tests.conftest import free_port

RANK_SCRIPT = r"""
import json, os, sys
import torch.distributed as dist
from dpr_data.loaders import pretrain_loader
dist.init_process_group("gloo")
L = pretrain_loader(sys.argv[1], "train", batch_size=2, resolution=32, seed=3, num_workers=1)
keys = [k for b in L for k in b["key"]]
out = [None, None]
dist.all_gather_object(out, keys)
if dist.get_rank() == 0:
    print(json.dumps(out))
dist.destroy_process_group()
"""


@pytest.fixture(scope="module")
def shards(sample_source, tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp") / "out"
    # one shard only: more ranks x workers than shards must still work
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=1, workers=1, progress=False))
    return out


def test_two_gloo_ranks_get_equal_disjoint_batches(shards, tmp_path):
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": free_port(), "WORLD_SIZE": "2"}
    procs = [subprocess.Popen([sys.executable, str(script), str(shards)], env={**env, "RANK": str(r)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    a, b = json.loads(outs[0][0].strip().splitlines()[-1])
    assert len(a) == len(b) == 10  # 21 train frames: 10 per rank, 5 batches of 2 each
    assert not set(a) & set(b)
