"""Encoders: local weights only, torchvision's ImageNet layout, safetensors, refused files."""

from __future__ import annotations

import pytest
import torch
import torchvision

from dpr_models.encoders import resnet18_encoder


def test_torchvision_resnet18_state_dict_loads_into_the_encoder_and_gives_its_features(tmp_path):
    torch.manual_seed(0)
    net = torchvision.models.resnet18(weights=None).eval()  # the layout of torchvision's ImageNet file
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(net.state_dict(), path)  # classifier (fc.*) included, as in the published file
    enc = resnet18_encoder(weights=path).eval()
    x = torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        ref = torch.nn.Sequential(*list(net.children())[:-2])(x)  # torchvision's own trunk
        torch.testing.assert_close(enc(x), ref)
    assert enc(x).shape == (2, 512, 4, 4)


def test_pickled_objects_are_refused_and_missing_weights_named(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("unpickled!",))

    bad = tmp_path / "evil.pth"
    torch.save({"conv1.weight": Evil()}, bad)
    with pytest.raises(Exception, match="Weights only load failed|Unsupported global"):
        resnet18_encoder(weights=bad)  # weights_only=True: never executes what it reads
    partial = tmp_path / "partial.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, partial)
    with pytest.raises(ValueError, match="missing encoder weights"):
        resnet18_encoder(weights=partial)


@pytest.mark.parametrize("in_channels", [3, 4])
def test_saved_encoders_are_in_torchvisions_key_layout_and_old_files_still_load(in_channels, tmp_path):
    """encoder.safetensors (as every trainer writes it through save_checkpoint) loads into torchvision's resnet18
    with only fc.* missing (the RGBD one with a 4-channel conv1) and gives the same features; files written in the
    older body.N layout keep loading."""
    from safetensors.torch import load_file, save_file

    from dpr_models.checkpoint import save_checkpoint

    torch.manual_seed(1)
    enc = resnet18_encoder(in_channels).eval()
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)
    ckpt = save_checkpoint(tmp_path / "00000001", enc, enc, opt, {}, {})
    state = load_file(str(ckpt / "encoder.safetensors"))
    assert "conv1.weight" in state and "layer1.0.bn1.running_mean" in state and not any(k.startswith("body") for k in state)
    net = torchvision.models.resnet18(weights=None)
    if in_channels == 4:
        net.conv1 = torch.nn.Conv2d(4, 64, 7, 2, 3, bias=False)
    missing, unexpected = net.load_state_dict(state, strict=False)
    assert sorted(missing) == ["fc.bias", "fc.weight"] and unexpected == []
    x = torch.randn(2, in_channels, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(torch.nn.Sequential(*list(net.eval().children())[:-2])(x), enc(x))
        torch.testing.assert_close(resnet18_encoder(in_channels, ckpt / "encoder.safetensors").eval()(x), enc(x))
        old = tmp_path / "old.safetensors"
        save_file({k: v.contiguous() for k, v in enc.state_dict().items()}, str(old))  # the body.N layout
        torch.testing.assert_close(resnet18_encoder(in_channels, old).eval()(x), enc(x))
