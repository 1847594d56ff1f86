"""A demos task converted from ManiSkill's own file (its images at 64 px) and a short BC run on it, shared by the bc
tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from dpr_models.cli import main
from tests.conftest import built_once

SIZE = 64  # the side of the demos' images (and so of the eval envs' cameras)
FAST = ["--epochs", "2", "--batch-size", "32", "--num-workers", "0", "--no-progress", "--device", "cpu"]


@pytest.fixture(scope="session")
def demos(ms3_demos_64) -> Path:
    """ManiSkill's own PickCube-v1 demos, one camera at SIZE px: what the bc tests train on."""
    return ms3_demos_64


@pytest.fixture(scope="session")
def run(demos, tmp_path_factory) -> Path:
    def build(d: Path) -> None:
        assert main(["bc", "--demos", str(demos), "--out", str(d / "run"), *FAST, "--eval-every", "2", "--episodes",
                     "2", "--max-episode-steps", "4"]) == 0

    return built_once(tmp_path_factory, "bc", build) / "run"
