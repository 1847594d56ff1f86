"""Which device a run uses, and moving (nested) batches onto it."""

from __future__ import annotations

import os

import torch


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; any other name as torch spells it. Under torchrun a bare
    'cuda' becomes this process's GPU (LOCAL_RANK), which is also made the current device. A device that does
    not exist here is a ValueError (one line for the CLI), not a CUDA traceback."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name}: not a device name torch knows (cpu, cuda, cuda:N, auto)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: no CUDA device is available on this machine")
        if device.index is None:
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        if device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        torch.cuda.set_device(device)
    return device


def to_device(batch: dict, device: torch.device) -> dict:
    """Tensors (also one level down, e.g. the proprio groups) moved to `device`; everything else as it is."""
    def move(v):
        if isinstance(v, dict):
            return {k: move(x) for k, x in v.items()}
        return v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v

    return {k: move(v) for k, v in batch.items()}
