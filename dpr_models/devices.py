"""Which device a run uses, and moving (nested) batches onto it."""

from __future__ import annotations

import logging
import os
import platform
from contextlib import contextmanager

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


def cpu_computes_bf16() -> bool:
    """Whether this CPU has bf16 arithmetic (x86: AVX512-BF16 or AMX). Without it torch's CPU bf16 autocast is
    emulated: a ResNet18 step at 64 px ran 25x slower than in float32 on an AVX2 CPU. True where torch cannot
    say (another architecture, or a torch without these checks)."""
    if platform.machine().lower() not in ("x86_64", "amd64", "i386", "i686"):
        return True
    checks = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    checks = [c for c in checks if c is not None]
    try:
        return not checks or any(c() for c in checks)
    except RuntimeError:
        return True


def bf16_autocast(device: torch.device, enabled: bool, warn: bool = True):
    """torch.autocast to bf16 on `device` (off: a no-op context); `warn` logs a warning where the CPU would
    emulate it (see cpu_computes_bf16)."""
    if enabled and warn and device.type == "cpu" and not cpu_computes_bf16():
        logging.getLogger(__name__).warning("bf16 autocast on a CPU without bf16 arithmetic (AVX512-BF16 or AMX) is "
                                            "emulated, many times slower than float32: pass --no-bf16")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def to_device(batch: dict, device: torch.device) -> dict:
    """Tensors (also one level down, e.g. the proprio groups) moved to `device`; everything else as it is."""
    def move(v):
        if isinstance(v, dict):
            return {k: move(x) for k, x in v.items()}
        return v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v

    return {k: move(v) for k, v in batch.items()}


@contextmanager
def torch_threads(n: int | None):
    """torch's intra-op thread count set to `n` inside the block (None: left as it is) and the caller's restored
    after it, also on an error: evaluations run on one thread, as their worker processes do, so a policy's floats
    and its episodes are the same either way."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
