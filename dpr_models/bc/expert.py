"""A BC run or checkpoint as a collect-demos expert (the `dpr.experts` entry point `policy`; the interface is
documented in dpr_data/maniskill/experts/policy.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dpr_data.loaders import OnlineObservations, check_has_images

from ..devices import to_device
from .evaluate import dataset_of, load_policy, resolve_checkpoint


class BCExpert:
    """Acts with a BC policy on raw ManiSkill observations, through its training observation pipeline."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        self.checkpoint = resolve_checkpoint(Path(checkpoint), "best")
        self.policy, cfg = load_policy(self.checkpoint, device)
        self.device = torch.device(device)
        self.obs = OnlineObservations(dataset_of(self.checkpoint, cfg), depth=cfg["spec"]["in_channels"] == 4)
        check_has_images(self.obs.extra, self.obs.root)
        self.task = self.obs.task
        self.shader = self.obs.shader
        self.control_mode = self.obs.extra["control_mode"]
        self.image_size = int(self.obs.extra["image_size"])
        self.cameras = list(self.obs.transform.cameras)
        self.depth = self.obs.transform.depth
        self.action_dim = int(cfg["spec"]["action_dim"])

    def act(self, obs, env) -> np.ndarray:
        b = to_device(self.obs.batch(obs, env), self.device)
        with torch.no_grad():
            a = self.policy(b["images"], b["proprio"], b["goal"])
        return self.obs.action(a)[0]


def load_expert(path: str) -> BCExpert:
    return BCExpert(path)
