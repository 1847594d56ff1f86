"""Builds for the card tests: the procedural ScanNet sample and the ManiSkill 2 fixture file, built once."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dpr_data.cards.card import write_card
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from tests.conftest import built_once


@pytest.fixture(scope="session")
def scannet_build(sample_source, tmp_path_factory) -> Path:
    def build(d: Path) -> None:
        report = build_scannet(BuildScanNetConfig(source=sample_source, out=d / "scannet", frame_skip=5, workers=1,
                                                  progress=False))
        assert report.ok

    return built_once(tmp_path_factory, "card-scannet", build) / "scannet"


@pytest.fixture(scope="session")
def demos_build(ms2_demos) -> Path:
    return ms2_demos


@pytest.fixture(params=["scannet", "demos"])
def carded(request, tmp_path) -> Path:
    """A private copy of a build (tests may damage it) with its card written."""
    src = request.getfixturevalue(f"{request.param}_build")
    out = tmp_path / src.name
    shutil.copytree(src, out)
    write_card(out)
    return out
