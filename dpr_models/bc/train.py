"""Behaviour cloning: MSE to the expert's (normalised) action, val loss every epoch, online evaluation every
`eval_every` epochs, the best checkpoint by success rate kept.

    RUN/config.json         the resolved config, plus the policy's spec (group sizes, goal, action, channels)
    RUN/metrics.csv, tb/    per epoch: train_loss, val_loss, lr, samples_per_s, success_rate (when evaluated),
                            seconds (the run's wall time so far: set-up, feature caching, training, evaluation;
                            summed over its resumes)
    RUN/evals/epoch-NNNN.json  each online evaluation (see evaluate.py)
    RUN/eval.json           the best evaluation so far (success_rate, episodes, seeds, per-episode results)
    RUN/checkpoints/<epoch>/  config.json + model/encoder/optimizer/rng safetensors + state.json;
                              only `last` and `best` are kept (symlinks)
    RUN/dataset/            the demos' manifest.json, stats.json, index.parquet (used when the demos move)
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from dpr_data.loaders import ShardRoot, bc_loader, rebuilt
from dpr_data.shards.manifest import write_json_atomic

from ..checkpoint import (
    keep_dataset_metadata,
    link,
    load_checkpoint,
    prune_checkpoints,
    resume_mismatch,
    save_checkpoint,
    saved_config,
)
from ..devices import bf16_autocast, resolve_device, to_device
from ..errors import check_finite_loss, check_finite_weights
from ..optim.schedules import cosine_lr
from ..policy.policy import BCPolicy, build_policy
from ..runs import RunFolder
from .config import RESUMABLE, BCConfig
from .evaluate import evaluate_checkpoint
from .features import cached_features, split_exists

log = logging.getLogger(__name__)
METRICS = ("epoch", "step", "train_loss", "val_loss", "lr", "samples_per_s", "success_rate", "success_at_end",
           "mean_return", "seconds")


def bc_loss(policy: BCPolicy, batch: dict) -> torch.Tensor:
    if "features" in batch:  # a frozen encoder's cached output
        pred = policy.from_features(batch["features"], batch["proprio"], batch["goal"])
    else:
        pred = policy(batch["images"], batch["proprio"], batch["goal"])
    return F.mse_loss(pred.float(), batch["action"].float())


def validation_loss(policy: BCPolicy, loader, device: torch.device, autocast) -> float | None:
    if loader is None:
        return None
    policy.eval()
    total, n = 0.0, 0
    with torch.no_grad(), autocast:
        for batch in loader:
            b = to_device(batch, device)
            total += float(bc_loss(policy, b)) * len(batch["key"])
            n += len(batch["key"])
    policy.train()
    return total / max(1, n)


def train(cfg: BCConfig) -> dict:
    """Run (or resume) BC; returns the last epoch's metrics."""
    t0 = time.perf_counter()
    device = resolve_device(cfg.device)
    run = RunFolder(cfg.out, "bc", METRICS, "bc")
    out, ckpts = run.out, run.ckpts
    torch.manual_seed(cfg.seed)
    depth = cfg.policy.rgbd
    train_args = dict(batch_size=cfg.batch_size, seed=cfg.seed, num_workers=cfg.num_workers, depth=depth,
                      pin_memory=device.type == "cuda")
    loader = bc_loader(cfg.demos, "train", shift=cfg.shift, **train_args)
    spec = loader.transform.spec()
    policy = build_policy(cfg.policy, spec).to(device)
    optimizer = torch.optim.AdamW(policy.param_groups(cfg.lr, cfg.weight_decay))
    config = {**cfg.to_json(), "spec": spec}
    total = cfg.epochs * len(loader)
    run.guard(cfg.resume)
    start, step, best = 0, 0, None
    if cfg.resume:
        saved = saved_config(ckpts / "last")
        saved.setdefault("random_shift", 0)  # a run from before the option trained on unshifted images
        changed = resume_mismatch(saved, config, RESUMABLE, paths=("demos",))
        if changed:
            raise ValueError(f"{out}: --resume with other options than the run's: {'; '.join(changed)}")
        if (out / "dataset" / "manifest.json").exists():  # the demos' manifest as the run began
            why = rebuilt(ShardRoot(out / "dataset").manifest(), ShardRoot(cfg.demos).manifest())
            if why:
                raise ValueError(f"{out}: --resume over other data: {cfg.demos}: {why}; start a new --out (or "
                                 "restore the demos the run began on)")
        state = load_checkpoint(ckpts / "last", policy, optimizer, needs=("epoch", "step"))
        start, step, best = state["epoch"] + 1, state["step"], state.get("best")
    if cfg.policy.frozen and cfg.shift and cfg.cache_features:
        log.warning("a frozen encoder with --random-shift %d: its features differ at every step, so it runs at every "
                    "step (no feature cache)", cfg.shift)
    features = {}
    if cfg.cached:  # computed once, or read from the cache; the stream then reads them in place of the shards
        image = loader.transform.image_identity()
        features = {split: cached_features(cfg.demos, split, policy.encoder, image, depth, device,
                                           cfg.feature_cache, cfg.progress) for split in ("train", "val")
                    if split_exists(cfg.demos, split)}
        loader = bc_loader(cfg.demos, "train", features=features["train"], **train_args)
    val = None  # no val split (tiny datasets): the val loss is left empty
    try:
        n_val = bc_loader(cfg.demos, "val", batch_size=1, depth=depth, normalize=False).samples_per_epoch
        # whole batches only (as every loader batches): a split smaller than the batch is one batch
        val = bc_loader(cfg.demos, "val", batch_size=min(cfg.batch_size, n_val), seed=cfg.seed, num_workers=0,
                        depth=depth, shuffle=False, features=features.get("val"))
    except ValueError as e:
        log.warning("no val loss: %s", e)
    run.write_config(config)
    keep_dataset_metadata(Path(cfg.demos), out / "dataset")
    kept = run.open_log((lambda r: int(r["epoch"]) < start) if cfg.resume else None)  # epochs it redoes: dropped
    # wall time of the run so far (set-up and feature caching, training, evaluation), summed over its resumes
    clock = t0 - (float(kept[-1]["seconds"]) if kept and kept[-1].get("seconds") else 0.0)
    autocast = bf16_autocast(device, cfg.bf16)
    row: dict = {"epoch": start - 1, "nothing_to_do": True}  # replaced by the first epoch's metrics
    bar = tqdm(total=total, initial=step, unit="step", desc="bc", disable=not cfg.progress, dynamic_ncols=True)
    try:
        policy.train()
        for epoch in range(start, cfg.epochs):
            loader.set_epoch(epoch)
            t, seen, loss_sum = time.perf_counter(), 0, 0.0
            for batch in loader:
                b = to_device(batch, device)
                lr = cosine_lr(step, total, cfg.lr, cfg.final_lr, 0.0)
                for g in optimizer.param_groups:
                    g["lr"] = lr * g.get("lr_mult", 1.0)
                with autocast:
                    loss = bc_loss(policy, b)
                value = float(loss.detach())
                check_finite_loss(value, f"{out}: epoch {epoch}, step {step}", ckpts / "last")  # before the update
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                step += 1
                seen += len(batch["key"])
                loss_sum += value * len(batch["key"])
                bar.update()
                bar.set_postfix(epoch=epoch, loss=f"{loss_sum / seen:.4f}")
            row = {"epoch": epoch, "step": step, "train_loss": loss_sum / max(1, seen), "lr": lr,
                   "samples_per_s": seen / (time.perf_counter() - t),
                   "val_loss": validation_loss(policy, val, device, autocast)}
            name = f"{epoch:05d}"
            check_finite_weights(policy, f"{out}: epoch {epoch}", ckpts / "last")
            # `last` moves to this epoch only once its evaluation, state and metrics are written: a run killed
            # anywhere before that redoes the whole epoch (deterministically) on --resume
            save_checkpoint(ckpts / name, policy, policy.encoder, optimizer, {**config, "epoch": epoch},
                            {"epoch": epoch, "step": step, "best": best}, link_last=False)
            if cfg.evaluates(epoch):
                res = evaluate_checkpoint(ckpts / name, cfg.demos, cfg.evaluation, str(device),
                                          video_dir=out / "videos" / f"epoch-{epoch:04d}" if cfg.evaluation.save_videos else None,
                                          progress=cfg.progress)
                res["epoch"] = epoch
                (out / "evals").mkdir(exist_ok=True)
                write_json_atomic(out / "evals" / f"epoch-{epoch:04d}.json", res)
                row.update(success_rate=res["success_rate"], success_at_end=res["success_at_end"],
                           mean_return=res["mean_return"])
                if best is None or res["success_rate"] > best["success_rate"]:
                    best = {"epoch": epoch, "checkpoint": name, "success_rate": res["success_rate"]}
                    link(ckpts, "best", name)
                    write_json_atomic(out / "eval.json", res)
                # the state saved with this epoch must know the best (a resume continues from it)
                write_json_atomic(ckpts / name / "state.json", {"epoch": epoch, "step": step, "best": best})
            row["seconds"] = time.perf_counter() - clock
            run.log(row, epoch, "epoch")
            link(ckpts, "last", name)
            prune_checkpoints(ckpts, linked=("last", "best"))  # only the checkpoints last and best point at
            log.info("epoch %d: %s", epoch, row)
    finally:
        bar.close()
        run.close()
    return {**row, "best": best}
