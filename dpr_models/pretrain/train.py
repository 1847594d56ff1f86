"""The pretraining loop: one CPU, one GPU, or many through torchrun (DDP; gloo on CPU, nccl on CUDA).

    dpr-train pretrain --data OUT --method dpr --out RUN                       # one device
    torchrun --nproc-per-node 8 -m dpr_models.cli pretrain --data OUT --out RUN  # one node, 8 GPUs
    torchrun --nnodes 4 --nproc-per-node 8 --rdzv-backend c10d --rdzv-endpoint HOST:29500 \\
        -m dpr_models.cli pretrain --data OUT --out RUN                         # 4 nodes
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import replace
from pathlib import Path

import torch
from tqdm import tqdm

from dpr_data.loaders import FinishViews, ShardRoot, fingerprint, pair_loader, pretrain_loader

from ..checkpoint import load_checkpoint, prune_checkpoints, save_checkpoint, saved_config
from ..devices import bf16_autocast, resolve_device
from ..errors import check_finite_loss, check_finite_weights
from ..global_bn import convert_to_global_bn
from ..optim.lars import LARS
from ..optim.schedules import cosine_lr, momentum
from ..runs import RunFolder
from .config import PretrainConfig
from .model import PretrainModel, batch_loss, make_model

log = logging.getLogger(__name__)
METRICS = ("step", "epoch", "resolution", "loss", "loss_pix", "loss_ins", "positive_fraction",
           "depth_pruned_fraction", "lr", "momentum",
           "trust_ratio_mean", "trust_ratio_min", "trust_ratio_max", "samples_per_s")


def _init_distributed(device: torch.device) -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if world > 1:
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def run_color(cfg: PretrainConfig, ckpts: Path) -> str:
    """The colour jitter the run makes its views with: --color, but a run resumed from before that option (its
    saved options lack it) goes on with the HSV steps it used; train() saves that choice in the run's options, so
    its later resumes are asked for --color hsv by name."""
    if cfg.resume and (ckpts / "last").exists() and "color" not in saved_config(ckpts / "last"):
        return "hsv"
    return cfg.color


def train(cfg: PretrainConfig) -> dict:
    """Run (or resume) pretraining; returns the last step's metrics."""
    device = resolve_device(cfg.device)
    rank, world = _init_distributed(device)
    if cfg.batch_size % world:
        raise ValueError(f"--batch-size {cfg.batch_size} is not divisible by {world} ranks")
    run = RunFolder(cfg.out, "pretrain", METRICS, "pretrain")
    out, ckpts = run.out, run.ckpts
    torch.manual_seed(cfg.seed)
    model, ddp = distribute(make_model(cfg).to(device), world)
    optimizer = LARS([p for p in model.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay)
    run.guard(cfg.resume)
    cfg = replace(cfg, color=run_color(cfg, ckpts))  # saved with the run: a later resume is held to it by name
    color = cfg.color
    common = dict(batch_size=cfg.batch_size // world, resolution=cfg.low_resolution, seed=cfg.seed,
                  num_workers=cfg.num_workers, rank=rank, world_size=world, pin_memory=device.type == "cuda",
                  normalize=False, color=color)
    if cfg.method == "pri3d":  # two frames of one scene, matched through depth and poses
        loader = pair_loader(cfg.data, "train", overlap=tuple(cfg.pri3d_overlap), **common)
        views = loader
    else:
        loader = pretrain_loader(cfg.data, "train", augment=cfg.augment, **common)
        views = loader.transform
    finish = FinishViews()  # the device half of the chosen augment mode
    total = cfg.epochs * len(loader)
    step = 0
    data = fingerprint(ShardRoot(cfg.data).manifest())
    if cfg.resume:
        saved = saved_config(ckpts / "last")
        changed = cfg.resume_mismatch(saved)
        if changed:
            raise ValueError(f"{out}: --resume with other options than the run's: {'; '.join(changed)}")
        state = load_checkpoint(ckpts / "last", model, optimizer, needs=("step", "loader"))
        if state.get("data", data) != data:  # runs from before the fingerprint resume as they did
            raise ValueError(f"{out}: --resume over other data: {cfg.data} holds another build than the one this run "
                             f"began on (its shards' fingerprint {data[:12]}, the run's {state['data'][:12]}); start a "
                             "new --out (or restore the data)")
        step = state["step"]
        try:
            loader.load_state_dict(state["loader"])
        except ValueError as e:
            raise ValueError(f"{ckpts / 'last' / 'state.json'}: {e}") from None
    if rank == 0:
        run.write_config(cfg.to_json())
        run.open_log((lambda r: int(r["step"]) <= step) if cfg.resume else None)  # steps after the checkpoint: redone
    last_stop = min(total, cfg.max_steps) if cfg.max_steps else total
    bar = tqdm(total=last_stop, initial=step, unit="step", desc=f"pretrain {cfg.method}",
               disable=not cfg.progress or rank != 0, dynamic_ncols=True)
    row: dict = {"step": step, "nothing_to_do": True}  # replaced by the first step's metrics
    autocast = bf16_autocast(device, cfg.bf16, warn=rank == 0)
    try:
        t = time.perf_counter()
        while step < last_stop:
            epoch = loader.epoch
            views.resolution = cfg.resolution(epoch)
            for batch in loader:
                batch = finish(batch, device, views.resolution)
                lr = cosine_lr(step, total, cfg.lr, cfg.final_lr, cfg.warmup_fraction)
                m = cfg.moco_momentum if cfg.method == "moco" else momentum(step, total, cfg.momentum_start)
                with autocast:
                    res = train_step(model, ddp, optimizer, batch, cfg, lr, m, world)
                step += 1
                now = time.perf_counter()
                row = {"step": step, "epoch": epoch, "resolution": views.resolution, "lr": lr, "momentum": m,
                       "samples_per_s": cfg.batch_size / (now - t), **{k: float(v.detach()) for k, v in res.items()}}
                ratios = list(optimizer.last_trust_ratios.values())
                if ratios:
                    row.update(trust_ratio_mean=sum(ratios) / len(ratios), trust_ratio_min=min(ratios),
                               trust_ratio_max=max(ratios))
                t = now
                check_finite_loss(row["loss"], f"{out}: step {step}", ckpts / "last")  # before this step is saved
                if rank == 0:
                    run.log(row, step, "step")
                    bar.update()
                    bar.set_postfix(loss=f"{row['loss']:.3f}", res=row["resolution"])
                    if step % cfg.checkpoint_every == 0 or step == last_stop:
                        check_finite_weights(model, f"{out}: step {step}", ckpts / "last")
                        save_checkpoint(ckpts / f"{step:08d}", model, model.encoder, optimizer, cfg.to_json(),
                                        {"step": step, "loader": loader.state_dict(), "data": data})
                        prune_checkpoints(ckpts, cfg.keep_checkpoints or None)  # 0: keep all
                if step == last_stop:
                    break
    finally:
        bar.close()
        run.close()
    return row


def distribute(model: PretrainModel, world: int):
    """(model, the module to run forward through): on W > 1 ranks, GlobalBatchNorm (statistics over the global
    batch, as on one device; for moco this stands in for MoCo's shuffled BN) and DDP. find_unused_parameters: without it the reducer missed gradients that pass
    through GlobalBatchNorm's all-reduce (seen with gloo: ranks ended the step with different gradients)."""
    if world == 1:
        return model, model
    model = convert_to_global_bn(model)
    if model.queue is not None:  # moco: every rank pushes the same gathered keys; no 32 MB broadcast each step
        torch.nn.parallel.DistributedDataParallel._set_params_and_buffers_to_ignore_for_model(
            model, ["queue.keys", "queue.ptr"])
    return model, torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)


def train_step(model, ddp, optimizer, batch: dict, cfg: PretrainConfig, lr: float, m: float, world: int = 1) -> dict:
    """One optimisation step: loss, backward, LARS, EMA update. Over W DDP ranks (each with its share of the
    global batch) it equals one step over the whole batch on one device (GlobalBatchNorm, all-reduced counts)."""
    for g in optimizer.param_groups:
        g["lr"] = lr
    if world > 1:
        class _Proxy(torch.nn.Module):  # route the forward through DDP so its gradient hooks run
            method = model.method

            def forward(self, v1, v2):
                return ddp(v1, v2)

        res = batch_loss(_Proxy(), batch, cfg, world, model.queue)
    else:
        res = batch_loss(model, batch, cfg, queue=model.queue)
    optimizer.zero_grad(set_to_none=True)
    res["loss"].backward()
    optimizer.step()
    model.momentum_update(m)
    keys = res.pop("keys", None)
    if keys is not None:  # moco: this step's keys join the queue after its loss used the old one
        model.queue.push(keys, world)
    return res
