"""Grad-CAM: the maps against an independent formulation and a synthetic encoder; the grids on real shards."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from dpr_models.encoders import resnet18_encoder
from dpr_models.encoders import resolve_encoder_weights as resolve_encoder
from dpr_models.gradcam import GradcamConfig, gradcam_maps, run_gradcam


class PoolEncoder(torch.nn.Module):
    """A synthetic encoder: cell (i, j) of the map is the mean of the image's 32 x 32 block (i, j)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(x, 32)


@pytest.fixture(scope="module")
def shards(sample_source, tmp_path_factory):
    out = tmp_path_factory.mktemp("gc") / "shards"
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=2, size="80x60", workers=1,
                                     progress=False))
    return out


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("enc") / "encoder.safetensors"
    save_file({k: v.contiguous() for k, v in resnet18_encoder().state_dict().items()}, str(path))
    return path


def test_the_cam_peaks_where_the_features_come_from():
    # the map depends on block (2, 1) only (a non-square image, to catch a swapped H and W)
    img = torch.zeros(1, 3, 96, 160)
    img[:, :, 64:96, 32:64] = 1.0
    cam = gradcam_maps(PoolEncoder(), img)[0]
    assert cam.shape == (96, 160)
    r, c = divmod(int(cam.argmax()), 160)
    assert 64 <= r < 96 and 32 <= c < 64
    assert cam[78:82, 46:50].min() > 0.9  # the block's centre
    assert cam[:32].max() == 0 and cam[:, 96:].max() == 0  # more than a cell away: bilinear cannot reach


def test_the_target_is_the_pooled_feature_norm_not_the_sum():
    # a small strong patch (channel 0) against a weak background covering 14 of the 15 cells (channel 1):
    # the background dominates the pooled feature, so the L2-norm target points at it; a plain sum would not
    img = torch.zeros(1, 3, 96, 160)
    img[:, 1] = 1.0
    img[:, 1, 0:32, 0:32] = 0.0
    img[:, 0, 0:32, 0:32] = 2.0
    cam = gradcam_maps(PoolEncoder(), img)[0]
    assert cam[:16, :16].max() == 0  # 2/15 x 2 < 14/15 x 1: the patch is the minimum, which min-max sends to 0
    assert cam[48:, 48:].min() > 0.999  # cells of background only


def test_the_maps_equal_the_closed_form_on_a_resnet():
    # d||mean A|| / dA = mean A / (||mean A|| h w): the CAM is ReLU(A . mean A), whatever autograd says
    torch.manual_seed(0)
    enc = resnet18_encoder().train()
    x = torch.randn(3, 3, 64, 96)
    cam = gradcam_maps(enc, x)
    assert enc.training  # the mode it came in
    assert cam.shape == (3, 64, 96) and cam.dtype == torch.float32
    assert cam.min() >= 0 and cam.max() <= 1
    with torch.no_grad():
        a = enc.eval()(x)
        ref = F.relu((a * a.mean(dim=(2, 3), keepdim=True)).sum(1, keepdim=True))
        ref = F.interpolate(ref, size=(64, 96), mode="bilinear", align_corners=False)[:, 0]
        lo, hi = ref.amin(dim=(1, 2), keepdim=True), ref.amax(dim=(1, 2), keepdim=True)
        ref = (ref - lo) / (hi - lo)
    torch.testing.assert_close(cam, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(gradcam_maps(enc, x[1:2])[0], cam[1], atol=1e-5, rtol=0)  # independent of the batch
    assert all(float(m.amax()) == pytest.approx(1.0) for m in cam)
    with torch.no_grad():  # as a caller's evaluation loop might
        torch.testing.assert_close(gradcam_maps(enc, x), cam)


def test_run_gradcam_writes_the_grids_and_their_record(shards, encoder_file, tmp_path):
    cfg = GradcamConfig(encoder=encoder_file.parent, data=shards, out=tmp_path / "gc", num_frames=3,
                        frames_per_png=2, resolution=64, device="cpu")
    pngs = run_gradcam(cfg)
    assert [p.name for p in pngs] == ["gradcam-000.png", "gradcam-001.png"]
    for png, rows in zip(pngs, (2, 1)):
        img = cv2.imread(str(png), cv2.IMREAD_COLOR)
        assert img.shape == (64 * rows, 3 * 64, 3)
        rgb, overlay, depth = img[:64, :64], img[:64, 64:128], img[:64, 128:]
        for panel in (rgb, overlay, depth):
            assert panel.std() > 1.0  # not constant
        assert np.abs(overlay.astype(int) - rgb.astype(int)).mean() > 5  # the CAM is drawn on top
    record = json.loads((tmp_path / "gc" / "gradcam.json").read_text())
    assert record["encoder"] == str(encoder_file.resolve())
    assert len(record["keys"]) == 3 and all(k.startswith("scene0011_00/") for k in record["keys"])  # the val scene
    assert record["pngs"]["gradcam-001.png"] == record["keys"][2:]
    assert record["config"]["resolution"] == 64
    # same seed, same frames: the same pictures, pixel for pixel
    again = run_gradcam(GradcamConfig(**{**vars(cfg), "out": tmp_path / "gc2"}))
    assert [p.name for p in again] == [p.name for p in pngs]
    for a, b in zip(again, pngs):
        first, second = cv2.imread(str(a)), cv2.imread(str(b))
        assert first is not None and second is not None and np.array_equal(first, second), a.name


def test_the_depth_panel_shows_the_stored_depth(shards, encoder_file, tmp_path):
    from dpr_models.gradcam import read_frames

    frames = read_frames(shards, "val", 2, 64, seed=0)
    assert frames[0]["rgb"].shape == (64, 64, 3) and frames[0]["rgb"].dtype == np.uint8
    d = frames[0]["depth"]
    assert d.shape == (64, 64) and d.dtype == np.float32
    valid = d[d > 0]
    assert valid.size > 0.5 * d.size and 0.2 < float(valid.min()) and float(valid.max()) < 20  # metres, not mm


def test_an_encoder_in_a_run_folder_is_found(encoder_file, tmp_path):
    last = tmp_path / "run" / "checkpoints" / "last"
    last.mkdir(parents=True)
    (last / "encoder.safetensors").write_bytes(encoder_file.read_bytes())
    assert resolve_encoder(tmp_path / "run") == last / "encoder.safetensors"
    assert resolve_encoder(encoder_file) == encoder_file


def test_bad_paths_raise_one_line_value_errors_naming_them(shards, encoder_file, tmp_path):
    missing = tmp_path / "nowhere" / "encoder.safetensors"
    with pytest.raises(ValueError, match=str(missing)) as e:
        run_gradcam(GradcamConfig(encoder=missing, data=shards, out=tmp_path / "o"))
    assert "\n" not in str(e.value)
    not_a_build = tmp_path / "empty"
    not_a_build.mkdir()
    with pytest.raises(ValueError, match=f"{not_a_build}: not a build-scannet output"):
        run_gradcam(GradcamConfig(encoder=encoder_file, data=not_a_build, out=tmp_path / "o"))
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("field, value", [("num_frames", 0), ("frames_per_png", 0), ("resolution", 16),
                                          ("device", "gpu0"), ("split", "")])
def test_the_config_rejects_bad_values(field, value, tmp_path):
    with pytest.raises(ValueError, match=field.replace("_", "-")):
        GradcamConfig(encoder=tmp_path, data=tmp_path, out=tmp_path, **{field: value})
