"""Benchmark of BC training: finetuned against frozen, and frozen with its features cached, in one run.

    python pipelines/benchmarks/bench_bc.py --demos OUT/PickCube-v1 [--steps 20] [--batch-size 64] [--threads 2] [--bf16]
                                 [--device cuda]

Each mode trains the paper's policy on the same train split with the trainer's own loader and loss
(`dpr_models.bc.train.bc_loss`), for --steps optimizer steps after 2 warm-up steps (20x as many cached), in this
process:
- finetune: the encoder trained with the policy, random shift 4 px (the default recipe);
- frozen: the encoder fixed, run at every step (forward only);
- frozen-cached: the encoder's features computed once (their build time reported apart) and batched in place of
  the images (`--encoder-mode frozen` with the feature cache, the default for a frozen encoder).
Prints samples/s of each and its ratio to finetune (target: frozen-cached >= 20x finetune).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from dpr_data.tables import print_table


def steps_per_s(loader, policy, steps: int, device: torch.device, bf16: bool) -> float:
    from dpr_models.bc.train import bc_loss
    from dpr_models.devices import bf16_autocast, to_device

    opt = torch.optim.AdamW(policy.param_groups(3e-4, 1e-6))
    policy.train()
    done, t = 0, 0.0
    while done < steps + 2:
        for batch in loader:
            if done == 2:
                if device.type == "cuda":
                    torch.cuda.synchronize()
                t = time.perf_counter()
            with bf16_autocast(device, bf16):
                loss = bc_loss(policy, to_device(batch, device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            done += 1
            if done == steps + 2:
                break
    if device.type == "cuda":
        torch.cuda.synchronize()
    return steps * loader.batch_size / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1, help="DataLoader workers")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast (as dpr-train bc --bf16)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    from dpr_data.loaders import bc_loader
    from dpr_models.bc.features import cached_features
    from dpr_models.encoders import ResNet18Encoder
    from dpr_models.policy.config import PolicyConfig
    from dpr_models.policy.policy import build_policy

    common = dict(batch_size=args.batch_size, seed=0, num_workers=args.workers)
    rows, base = [], None
    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(0)
        weights = Path(tmp) / "encoder.safetensors"  # a frozen encoder's weights (random: only speed is measured)
        from safetensors.torch import save_file

        save_file(ResNet18Encoder().torchvision_state_dict(), str(weights))
        for mode in ("finetune", "frozen", "frozen-cached"):
            shift = 4 if mode == "finetune" else 0
            loader = bc_loader(args.demos, "train", shift=shift, **common)
            cfg = PolicyConfig(encoder="scratch" if mode == "finetune" else str(weights),
                               encoder_mode="finetune" if mode == "finetune" else "frozen")
            torch.manual_seed(0)
            policy = build_policy(cfg, loader.transform.spec()).to(device)
            note = ""
            if mode == "frozen-cached":
                t = time.perf_counter()
                table = cached_features(args.demos, "train", policy.encoder, loader.transform.image_identity(),
                                        False, device, Path(tmp) / "cache", progress=False)
                note = f"cache built once: {len(table)} samples in {time.perf_counter() - t:.0f} s"
                loader = bc_loader(args.demos, "train", features=table, **common)
            rate = steps_per_s(loader, policy, args.steps * (20 if mode == "frozen-cached" else 1), device,  # a like time
                               args.bf16)
            base = base or rate
            rows.append([mode, f"{rate:.0f}", f"{rate / base:.1f}x", note])
    print_table(["mode", "samples/s", "vs finetune", "note"], rows)


if __name__ == "__main__":
    main()
