"""Online and momentum branches of every pretraining method, and the loss of one batch.

dpr, pixcontrast:  encoder -> pixel projector (1x1-conv MLP on the map)           -> x  (B, 256, F, F)
                           -> instance projector (MLP on the pooled map) -> predictor -> p  (B, 256)
pixpro:            the same, with x passed through the pixel-propagation module    -> y
instance:          the instance branch alone (BYOL form)
moco:              encoder -> pooled -> MLP head (512, 512, 128)                     -> q  (B, 128), a key queue
pri3d:             encoder -> pixel projector, both views (frames of one scene), no momentum branch -> x1, x2
momentum:          EMA copies of the encoder and the projectors (not of the predictor or the propagation module)
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from ..encoders import resnet18_encoder
from ..losses.instance import symmetric_byol_loss
from ..losses.moco import KeyQueue, moco_infonce
from ..losses.pixel import GRID, TIED, dpr_pixel_loss
from ..losses.pixpro import PixelPropagation, pixpro_loss
from ..losses.pri3d import matched_features, point_info_nce
from .config import PretrainConfig

PIXEL_METHODS = ("dpr", "pixcontrast", "pixpro", "pri3d")


def conv_mlp(cin: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, hidden, 1), nn.BatchNorm2d(hidden), nn.ReLU(inplace=True), nn.Conv2d(hidden, out, 1))


def mlp(cin: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))


class PretrainModel(nn.Module):
    def __init__(self, method: str = "dpr", proj_dim: int = 256, hidden: int = 2048, queue_size: int = 65536,
                 moco_dim: int = 128, pixpro_gamma: float = 2.0):
        super().__init__()
        self.method = method
        self.encoder = resnet18_encoder()
        c = self.encoder.out_channels
        self.pixel_projector = conv_mlp(c, hidden, proj_dim) if method in PIXEL_METHODS else None
        self.propagation = PixelPropagation(proj_dim, pixpro_gamma) if method == "pixpro" else None
        if method == "moco":  # MoCo v2's head: no BN, the encoder's width as the hidden layer
            self.instance_projector = nn.Sequential(nn.Linear(c, c), nn.ReLU(inplace=True), nn.Linear(c, moco_dim))
            self.predictor = None
            self.queue = KeyQueue(queue_size, moco_dim)
        elif method == "pri3d":  # one network for both views: no instance branch, no momentum copies
            self.instance_projector = self.predictor = self.queue = None
        else:
            self.instance_projector = mlp(c, hidden, proj_dim)
            self.predictor = mlp(proj_dim, hidden, proj_dim)
            self.queue = None
        momentum = method != "pri3d"
        self.momentum_encoder = copy.deepcopy(self.encoder) if momentum else None
        self.momentum_pixel_projector = copy.deepcopy(self.pixel_projector) if momentum else None
        self.momentum_instance_projector = copy.deepcopy(self.instance_projector) if momentum else None
        for m in self._momentum_modules():
            for p in m.parameters():
                p.requires_grad_(False)

    def _pairs(self):
        return [(self.encoder, self.momentum_encoder), (self.pixel_projector, self.momentum_pixel_projector),
                (self.instance_projector, self.momentum_instance_projector)]

    def _momentum_modules(self):
        return [m for _, m in self._pairs() if m is not None]

    @torch.no_grad()
    def momentum_update(self, m: float) -> None:
        """momentum <- m * momentum + (1 - m) * online, parameters and BN statistics alike."""
        for online, mom in self._pairs():
            if online is None or mom is None:
                continue
            for po, pm in zip(online.parameters(), mom.parameters()):
                pm.mul_(m).add_(po.detach(), alpha=1 - m)
            for bo, bm in zip(online.buffers(), mom.buffers()):
                if bm.dtype.is_floating_point:
                    bm.mul_(m).add_(bo, alpha=1 - m)
                else:
                    bm.copy_(bo)

    def forward(self, view1: torch.Tensor, view2: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.method == "moco":  # MoCo v2 as published: queries from view 1, keys from view 2
            out = {"q": self.instance_projector(self.encoder(view1).mean((2, 3)))}
            with torch.no_grad():
                out["k"] = self.momentum_instance_projector(self.momentum_encoder(view2).mean((2, 3)))
            return out
        f1, f2 = self.encoder(view1), self.encoder(view2)
        if self.method == "pri3d":
            return {"x1": self.pixel_projector(f1), "x2": self.pixel_projector(f2)}
        out = {"p1": self.predictor(self.instance_projector(f1.mean((2, 3)))),
               "p2": self.predictor(self.instance_projector(f2.mean((2, 3))))}
        with torch.no_grad():
            g1, g2 = self.momentum_encoder(view1), self.momentum_encoder(view2)
            out["z1"] = self.momentum_instance_projector(g1.mean((2, 3)))
            out["z2"] = self.momentum_instance_projector(g2.mean((2, 3)))
            if self.pixel_projector is not None:
                out["k1"], out["k2"] = self.momentum_pixel_projector(g1), self.momentum_pixel_projector(g2)
        if self.pixel_projector is not None:
            out["x1"], out["x2"] = self.pixel_projector(f1), self.pixel_projector(f2)
        if self.propagation is not None:
            out["x1"], out["x2"] = self.propagation(out["x1"]), self.propagation(out["x2"])
        return out


def make_model(cfg: PretrainConfig) -> PretrainModel:
    return PretrainModel(cfg.method, queue_size=cfg.queue_size, pixpro_gamma=cfg.pixpro_gamma)


def batch_loss(model: PretrainModel, batch: dict, cfg: PretrainConfig, world_size: int = 1,
               queue: KeyQueue | None = None) -> dict[str, torch.Tensor]:
    """loss = loss_pix + alpha * loss_ins (instance: loss_ins only; moco: its InfoNCE against `queue`), with the
    fraction of cells that had positives. moco also returns this batch's keys as `keys`, for the queue."""
    out = model(batch["view1"], batch["view2"])
    with torch.autocast(batch["view1"].device.type, enabled=False):  # losses in float32, whatever the forward ran in
        if cfg.method == "moco":
            loss = moco_infonce(out["q"].float(), out["k"].float(), queue.keys, cfg.moco_tau)
            return {"loss": loss, "loss_ins": loss, "keys": out["k"].float()}
        return _losses(out, batch, cfg, world_size)


def _losses(out: dict, batch: dict, cfg: PretrainConfig, world_size: int) -> dict[str, torch.Tensor]:
    if cfg.method == "pri3d":
        # the subset of matches is drawn from the run's seed and the batch itself, not the global RNG (which the
        # DataLoader also draws from), so a resumed run draws the same subsets
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + int((batch["cell_match"].cpu() + 1).sum()))
        q, k = matched_features(out["x1"].float(), out["x2"].float(), batch["cell_match"], cfg.pri3d_matches, gen)
        loss = point_info_nce(q, k, cfg.pri3d_tau)
        frac = (batch["cell_match"] >= 0).float().mean()
        return {"loss": loss, "loss_pix": loss, "positive_fraction": frac}
    ins = symmetric_byol_loss(out["p1"].float(), out["p2"].float(), out["z1"].float(), out["z2"].float())
    res = {"loss_ins": ins}
    if cfg.method == "instance":
        res["loss"] = ins
        return res
    resolution = batch["view1"].shape[-1]
    if cfg.method == "pixpro":
        from ..losses.masks import image_mask

        positive = image_mask(batch["coords1"], batch["coords2"], out["x1"].shape[-1], cfg.pixpro_threshold,
                              resolution)
        pix = pixpro_loss(out["x1"].float(), out["x2"].float(), out["k1"].float(), out["k2"].float(), positive)
        res.update(loss_pix=pix, positive_fraction=positive.any(-1).float().mean(), loss=pix + cfg.alpha * ins)
        return res
    depth = ((batch["depth1"], batch["depth2"], batch["depth_valid1"], batch["depth_valid2"])
             if cfg.method == "dpr" else (None, None, None, None))
    pix, frac, pruned = dpr_pixel_loss(out["x1"].float(), out["x2"].float(), out["k1"].float(), out["k2"].float(),
                                       batch["coords1"], batch["coords2"], *depth,
                                       thresholds=TIED if cfg.thresholds == "tied" else GRID, tau=cfg.tau,
                                       depth_norm=cfg.depth_norm, max_depth=cfg.max_depth,
                                       min_span=cfg.min_depth_span, world_size=world_size, resolution=resolution,
                                       depth_range=batch.get("depth_range"))
    res.update(loss_pix=pix, positive_fraction=frac, depth_pruned_fraction=pruned, loss=pix + cfg.alpha * ins)
    return res
