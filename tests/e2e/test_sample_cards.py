"""The checked-in cards of the sample datasets (data_cards/) are what the current code writes, and pass --check."""

from __future__ import annotations

import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.conftest import FIXTURES, REPO


@pytest.mark.slow  # 80-90 s, nearly all make-sample's rendering; `make demo` regenerates the cards it checks
def test_checked_in_sample_cards_are_current(tmp_path):
    if not (FIXTURES / "maniskill2").is_dir():
        pytest.skip(f"fixtures missing: {FIXTURES}")
    r = subprocess.run([sys.executable, REPO / "pipelines" / "recipes" / "sample_cards.py", "--work", tmp_path / "work", "--dest",
                        tmp_path / "cards"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("scannet-sample", "maniskill-sample"):
        fresh = (tmp_path / "cards" / name / "README.md").read_bytes()
        kept = (REPO / "data_cards" / name / "README.md").read_bytes()
        # the cards name the absolute paths the manifests record: the build folder (demo_out/ of the clone that
        # wrote them, WORK here) and the fixture file
        fresh = fresh.replace(str(tmp_path / "work").encode(), b"WORK")
        fresh = fresh.replace(str(FIXTURES.resolve()).encode(), b"FIXTURES")
        kept = re.sub(rb"/[^\s`'\"]*?/demo_out", b"WORK", kept)
        kept = re.sub(rb"/[^\s`'\"]*?/fixtures(?=/)", b"FIXTURES", kept)
        # manifest.json records the build's absolute source folder: its size and hash follow the clone
        fresh, kept = (re.sub(rb"\| `manifest.json` \|[^\n]*", b"", x) for x in (fresh, kept))
        assert fresh == kept, f"data_cards/{name}/README.md is stale: run `python pipelines/recipes/sample_cards.py`"
        # the preview by its pixels, exactly, not its PNG bytes (another zlib or libpng writes other bytes for the
        # same image)
        a, b = (cv2.imread(str(d / name / "samples.png"), cv2.IMREAD_UNCHANGED) for d in (tmp_path / "cards",
                                                                                          REPO / "data_cards"))
        assert a is not None and b is not None and np.array_equal(a, b), f"data_cards/{name}/samples.png is stale"
