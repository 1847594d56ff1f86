"""make-sample's depth as rendered and with a structured-light sensor's noise (make-sample --depth-noise sensor)."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from dpr_data.scannet.sample import make_sample, sensor_noise
from dpr_data.scannet.sens import SensReader


def test_sensor_noise_grows_with_depth_is_quantised_in_inverse_depth_and_drops_edges():
    rng = np.random.default_rng(0)
    mm = np.full((200, 200), 1000, np.uint16)
    mm[:, 100:] = 3000  # a 2 m step: no reading along it
    mm[:5, :5] = 0  # invalid stays invalid
    out = sensor_noise(mm, rng)
    near, far = out[10:, 10:90].astype(float), out[10:, 110:].astype(float)
    near, far = near[near > 0], far[far > 0]
    assert 1.0 < near.std() < 6.0 and far.std() > 3 * near.std()  # 1.2 mm + 1.9 mm (z - 0.4)^2
    assert len(np.unique(far)) < 8  # quantised: 25 mm steps at 3 m
    assert (out[:, 99:101] == 0).all() and (out[:5, :5] == 0).all()
    dropped = 1 - (out[10:, 10:90] > 0).mean()
    assert 0.01 < dropped < 0.03  # 2% at random


def _depths(root, scene="scene0000_00"):
    with SensReader(root / "scans" / scene / f"{scene}.sens") as r:
        return [np.frombuffer(zlib.decompress(r.read(e).depth_bytes), np.uint16).reshape(480, 640)
                for e in r.index()]


def test_make_sample_depth_noise_sensor_renders_noisier_depth_of_the_same_scenes(tmp_path):
    scenes = {"scene0000_00": "train"}
    make_sample(tmp_path / "smooth", frames=3, scenes=scenes, progress=False, workers=1)
    make_sample(tmp_path / "noisy", frames=3, scenes=scenes, progress=False, workers=1, depth_noise="sensor")
    for smooth, noisy in zip(_depths(tmp_path / "smooth"), _depths(tmp_path / "noisy")):
        both = (smooth > 0) & (noisy > 0)
        assert both.mean() > 0.3 and np.median(np.abs(noisy[both].astype(int) - smooth[both])) < 30  # same scene
        assert (noisy[both] != smooth[both]).mean() > 0.5
        size = [len(cv2.imencode(".png", d, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]) for d in (smooth, noisy)]
        assert size[1] > 1.5 * size[0]  # what makes PNG slow on real scans
    with pytest.raises(ValueError, match="depth_noise must be one of none, sensor"):
        make_sample(tmp_path / "x", frames=1, scenes=scenes, progress=False, depth_noise="kinect")
