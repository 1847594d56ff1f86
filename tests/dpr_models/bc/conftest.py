"""A demos task converted from ManiSkill's own file and a short BC run on it, shared by the bc tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from dpr_models.cli import main
from tests.conftest import built_once

FAST = ["--epochs", "2", "--batch-size", "32", "--num-workers", "0", "--no-progress", "--device", "cpu"]


@pytest.fixture(scope="session")
def demos(ms3_demos) -> Path:
    return ms3_demos


@pytest.fixture(scope="session")
def run(demos, tmp_path_factory) -> Path:
    def build(d: Path) -> None:
        assert main(["bc", "--demos", str(demos), "--out", str(d / "run"), *FAST, "--eval-every", "2", "--episodes",
                     "2", "--max-episode-steps", "4"]) == 0

    return built_once(tmp_path_factory, "bc", build) / "run"
