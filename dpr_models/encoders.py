"""ResNet18 encoders returning the 512-channel feature map (no pooling, no classifier).

Weights are random by default or loaded from a local file (.safetensors, or a torch state dict loaded with
weights_only=True): nothing is downloaded. `in_channels=4` is the RGB-D variant (the RGBD-fusion baseline):
its first convolution gets a fourth input channel initialised to the mean of the RGB filters.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision

# body.N of our Sequential is torchvision resnet18's module NAMES[N] (relu and maxpool have no weights)
NAMES = ("conv1", "bn1", None, None, "layer1", "layer2", "layer3", "layer4")


class ResNet18Encoder(torch.nn.Module):
    out_channels = 512
    stride = 32

    def __init__(self, in_channels: int = 3):
        super().__init__()
        net = torchvision.models.resnet18(weights=None)
        if in_channels != 3:
            old = net.conv1
            net.conv1 = torch.nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
            with torch.no_grad():
                net.conv1.weight[:, :3] = old.weight
                net.conv1.weight[:, 3:] = old.weight.mean(1, keepdim=True)
        self.body = torch.nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2,
                                        net.layer3, net.layer4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, 512, ceil(H/32), ceil(W/32))."""
        return self.body(x)

    def torchvision_state_dict(self) -> dict[str, torch.Tensor]:
        """The weights under torchvision resnet18's names (`conv1.weight`, `layer1.0.bn1.running_mean`, ...; no
        `fc`): what encoder.safetensors holds, so `torchvision.models.resnet18().load_state_dict(load_file(p),
        strict=False)` (and timm, and any code that takes torchvision weights) loads it with only fc.* missing."""
        return {f"{NAMES[int(k.split('.')[1])]}.{k.split('.', 2)[2]}": v for k, v in self.state_dict().items()}


def load_state(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    return torch.load(path, map_location="cpu", weights_only=True)


def resolve_encoder_weights(path: str | Path) -> Path:
    """A weights file, a checkpoint folder (its encoder.safetensors) or a pretraining run (checkpoints/last)."""
    path = Path(path)
    for candidate in (path, path / "encoder.safetensors", path / "checkpoints" / "last" / "encoder.safetensors"):
        if candidate.is_file():
            return candidate
    raise ValueError(f"{path}: no encoder weights (a .safetensors/.pth file, a checkpoint folder with "
                     "encoder.safetensors, or a pretraining run folder)")


def resnet18_encoder(in_channels: int = 3, weights: str | Path | None = None) -> ResNet18Encoder:
    """A ResNet18 encoder; `weights` may be our encoder.safetensors (torchvision's names; files written before in
    our `body.N` names load too) or any torchvision resnet18 state dict.
    RGB weights loaded into the 4-channel variant keep their RGB filters; the depth filter is their mean."""
    enc = ResNet18Encoder(in_channels)
    if weights is not None:
        state = load_state(weights)
        if any(k.startswith("conv1.") for k in state):  # torchvision's names (what we write) -> ours
            state = {f"body.{NAMES.index(k.split('.')[0])}.{k.split('.', 1)[1]}": v for k, v in state.items()
                     if k.split(".")[0] in NAMES}
        w = state.get("body.0.weight")
        if w is not None and w.shape[1] != in_channels:
            if not (w.shape[1] == 3 and in_channels == 4):
                raise ValueError(f"{weights}: first convolution has {w.shape[1]} input channels, expected {in_channels}")
            state["body.0.weight"] = torch.cat([w, w.mean(1, keepdim=True)], dim=1)
        missing, unexpected = enc.load_state_dict(state, strict=False)
        if missing:
            raise ValueError(f"{weights}: missing encoder weights, e.g. {missing[0]}")
    return enc
