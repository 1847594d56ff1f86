"""Two-process gloo DDP: one step equals a single-process step on the same global batch; the CLI trains and resumes."""

from __future__ import annotations

import os
import subprocess
import sys

import torch
from safetensors.torch import load_file

from tests.conftest import free_port

SCRIPT = r"""
import os, sys, torch
from pathlib import Path
from safetensors.torch import save_file
from dpr_models.optim.lars import LARS
from dpr_models.pretrain.config import PretrainConfig
from dpr_models.pretrain.model import PretrainModel
from dpr_models.pretrain.train import distribute, train_step

def global_batch():
    g = torch.Generator().manual_seed(7)
    B, f = 4, 2
    return {
        "view1": torch.randn(B, 3, 64, 64, generator=g), "view2": torch.randn(B, 3, 64, 64, generator=g),
        "coords1": torch.tensor([[0.1, 0.1, 0.6, 0.7], [0.2, 0.0, 0.9, 0.5], [0.0, 0.3, 0.5, 0.9], [0.6, 0.1, 0.1, 0.8]]),
        "coords2": torch.tensor([[0.2, 0.2, 0.7, 0.8], [0.7, 0.1, 0.2, 0.6], [0.1, 0.2, 0.6, 1.0], [0.5, 0.0, 0.2, 0.7]]),
        "depth1": torch.rand(B, 1, f, f, generator=g) * 3, "depth2": torch.rand(B, 1, f, f, generator=g) * 3,
        "depth_valid1": torch.rand(B, 1, f, f, generator=g) > 0.2, "depth_valid2": torch.rand(B, 1, f, f, generator=g) > 0.2,
    }

mode, out = sys.argv[1], Path(sys.argv[2])
# float64: a 4-sample BatchNorm amplifies float32 rounding (which differs with the batch split and the CPU's
# kernels) to 1e-3 in the weights after one step; in float64 the two agree to 1e-14, a wrong reduction would not
torch.set_default_dtype(torch.float64)
cfg = PretrainConfig(data=Path("."), out=out, method="dpr", bf16=False)
torch.manual_seed(0)
model = PretrainModel("dpr", hidden=64)
batch = global_batch()
if mode == "ddp":
    torch.distributed.init_process_group("gloo")
    rank, world = torch.distributed.get_rank(), 2
    model, ddp = distribute(model, 2)
    batch = {k: v[2 * rank: 2 * rank + 2] for k, v in batch.items()}
else:
    rank, world, ddp = 0, 1, model
opt = LARS([p for p in model.parameters() if p.requires_grad], lr=0.1, weight_decay=1e-5)
res = train_step(model, ddp, opt, batch, cfg, lr=0.1, m=0.9, world=world)
if rank == 0:
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    state["loss"] = res["loss"].detach().reshape(1)
    save_file(state, str(out))
if mode == "ddp":
    torch.distributed.destroy_process_group()
"""


def test_ddp_step_equals_single_process_step(tmp_path):
    script = tmp_path / "step.py"
    script.write_text(SCRIPT)
    single = tmp_path / "single.safetensors"
    subprocess.run([sys.executable, str(script), "single", str(single)], check=True, timeout=300)
    ddp_out = tmp_path / "ddp.safetensors"
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": free_port(), "WORLD_SIZE": "2"}
    procs = [subprocess.Popen([sys.executable, str(script), "ddp", str(ddp_out)], env={**env, "RANK": str(r)})
             for r in range(2)]
    assert all(p.wait(timeout=300) == 0 for p in procs)
    a, b = load_file(str(single)), load_file(str(ddp_out))
    assert a.keys() == b.keys()
    for k in a:
        if k == "loss":
            continue  # rank 0's share of the loss vs the whole batch's: compared through the parameters
        if a[k].dtype.is_floating_point:
            torch.testing.assert_close(b[k], a[k], rtol=1e-9, atol=1e-11, msg=k)
        else:
            assert torch.equal(a[k], b[k]), k


def test_the_cli_trains_under_two_gloo_ranks(sample_source, tmp_path):
    """`dpr-train pretrain` as torchrun starts it (RANK, WORLD_SIZE, LOCAL_RANK): both ranks step in lockstep,
    rank 0 alone writes metrics and checkpoints, and a resume under two ranks continues."""
    import csv

    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    shards = tmp_path / "shards"
    build_scannet(BuildScanNetConfig(source=sample_source, out=shards, frame_skip=2, workers=1, progress=False))
    run = tmp_path / "run"

    def launch(*extra: str) -> None:
        env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": free_port(), "WORLD_SIZE": "2"}
        cmd = [sys.executable, "-m", "dpr_models.cli", "pretrain", "--data", str(shards), "--out", str(run),
               "--batch-size", "4", "--epochs", "2", "--low-resolution", "64", "--high-resolution", "64",
               "--num-workers", "0", "--checkpoint-every", "2", "--no-progress", "--no-bf16", *extra]
        procs = [subprocess.Popen(cmd, env={**env, "RANK": str(r), "LOCAL_RANK": str(r)}, stderr=subprocess.PIPE,
                                  text=True) for r in range(2)]
        errs = [p.communicate(timeout=300)[1] for p in procs]
        assert all(p.returncode == 0 for p in procs), errs

    launch("--max-steps", "2")
    launch("--resume")
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]  # 10 frames / 2 ranks / 2 per rank: 2 steps per epoch
    assert all(torch.isfinite(torch.tensor(float(r["loss"]))) for r in rows)
    assert (run / "checkpoints" / "last").resolve().name == "00000004"
