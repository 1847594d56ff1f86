"""The simulator's set-up helpers (dpr_data.maniskill.runtime), on the real ManiSkill env."""

from __future__ import annotations

import gc

import numpy as np

from dpr_data.maniskill import runtime

CAMERA_ENV = dict(obs_mode="rgb", control_mode="pd_ee_delta_pose",
                  sensor_configs=dict(width=32, height=32, shader_pack="minimal"))


def _first_image(env) -> np.ndarray:
    obs, _ = env.reset(seed=3)
    return np.asarray(obs["sensor_data"]["base_camera"]["rgb"].cpu())


def test_the_renderer_outlives_the_last_env_and_later_envs_render_the_same_pixels():
    """SAPIEN would free its renderer (and the BRDF table the first picture computes) with the process's last env;
    make_env keeps one render system per device instead (pipelines/diagnostics/bench_env_rebuild.py measures the effect)."""
    env = runtime.make_env("PickCube-v1", **CAMERA_ENV)
    device = str(env.unwrapped._render_device)
    first = _first_image(env)
    env.close()
    del env
    gc.collect()
    assert device in runtime._RENDERERS  # held by the module, not by any env
    kept = runtime._RENDERERS[device]
    again = runtime.make_env("PickCube-v1", **CAMERA_ENV)
    try:
        assert np.array_equal(_first_image(again), first) and first.std() > 5  # a real picture, the same one
    finally:
        again.close()
    assert runtime._RENDERERS[device] is kept  # one per device, not one per env
