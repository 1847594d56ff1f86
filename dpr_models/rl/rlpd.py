"""RLPD (Ball et al. 2023): SAC whose every batch is half demo transitions, half online ones (LayerNorm critics,
as sac.SAC has), after a BC warm start. DAPG's decaying demo term is added to the actor's loss as well, on the
demo half's expert actions, so the warm-started policy is not forgotten while the critics learn. Those batches
are all RLPD adds to sac.SAC.
"""

from __future__ import annotations

import torch

from .sac import FIELDS, SAC


class RLPD(SAC):
    """--algo rlpd: SAC with demos in every batch (`demos` is required)."""

    def sample(self, generator: torch.Generator) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """batch_size - batch_size // 2 online transitions and batch_size // 2 demo ones: the critic's batch sees
        the demo transitions as they happened (a DART build's stepped actions), the demo term the expert's own."""
        half = self.cfg.batch_size // 2
        online = self.replay.sample(self.cfg.batch_size - half, generator)
        j = torch.randint(len(self.demos), (half,), generator=generator)
        batch = {f: torch.cat([online[f], self.demos.transitions(f)[j]]) for f in FIELDS}
        return batch, {f: getattr(self.demos, f)[j] for f in FIELDS}
