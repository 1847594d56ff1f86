"""MoCo v2's InfoNCE against a queue of momentum keys (He et al. 2020; Chen et al. 2020)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def moco_infonce(q: torch.Tensor, k: torch.Tensor, queue: torch.Tensor, tau: float = 0.2) -> torch.Tensor:
    """q (B, D) queries, k (B, D) their positive keys (the momentum encoder's view of the same image), queue (K, D)
    negatives; all L2-normalised here. Cross-entropy of (B, 1 + K) logits [q.k, q.queue] / tau with label 0."""
    q, k, queue = F.normalize(q, dim=1), F.normalize(k.detach(), dim=1), F.normalize(queue.detach(), dim=1)
    logits = torch.cat([(q * k).sum(1, keepdim=True), q @ queue.T], 1) / tau
    return F.cross_entropy(logits, torch.zeros(len(q), dtype=torch.long, device=q.device))


class KeyQueue(torch.nn.Module):
    """A FIFO of the last `size` keys (buffers, so they are saved and resumed with the model). `push` takes this
    rank's keys and, inside DDP, all-gathers every rank's first, so every rank keeps the same queue (the global
    batch's keys, rank order), as MoCo's concat_all_gather does."""

    def __init__(self, size: int, dim: int):
        super().__init__()
        self.register_buffer("keys", F.normalize(torch.randn(size, dim), dim=1))
        self.register_buffer("ptr", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def push(self, k: torch.Tensor, world_size: int = 1) -> None:
        k = F.normalize(k.detach().float(), dim=1)
        if world_size > 1:
            import torch.distributed as dist

            parts = [torch.empty_like(k) for _ in range(world_size)]
            dist.all_gather(parts, k.contiguous())
            k = torch.cat(parts)
        size, n = len(self.keys), len(k)
        if n >= size:
            self.keys.copy_(k[-size:])
            self.ptr.zero_()
            return
        idx = (self.ptr + torch.arange(n, device=k.device)) % size
        self.keys[idx] = k
        self.ptr.copy_((self.ptr + n) % size)
