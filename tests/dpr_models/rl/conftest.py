"""A tiny dapg run on ManiSkill's own PickCube-v1 demos (converted), shared by the rl tests."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from dpr_models.cli import main
from tests.conftest import built_once

TINY = ["--steps-per-iteration", "100", "--bc-epochs", "3", "--eval-episodes", "2", "--eval-every", "1",
        "--minibatch-size", "50", "--update-epochs", "2", "--max-episode-steps", "20", "--no-progress"]


# the shared run's options besides task, demos and out: 2 iterations, the first a value warm-up
RUN = ["--workers", "2", "--total-env-steps", "200", "--keep-checkpoints", "5", "--value-warmup", "1", *TINY]


def rows(run: Path) -> list[dict]:
    return list(csv.DictReader(open(run / "metrics.csv")))


@pytest.fixture(scope="session")
def dapg_run(ms3_demos, tmp_path_factory) -> Path:
    def build(d: Path) -> None:
        assert main(["dapg", "--task", "PickCube-v1", "--demos", str(ms3_demos), "--out", str(d / "run"), *RUN]) == 0

    return built_once(tmp_path_factory, "dapg", build) / "run"


