"""The checked-in cards of the sample datasets (data_cards/) are what the current code writes, and pass --check."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.conftest import FIXTURES, REPO


def test_checked_in_sample_cards_are_current(tmp_path):
    if not (FIXTURES / "maniskill2").is_dir():
        pytest.skip(f"fixtures missing: {FIXTURES}")
    r = subprocess.run([sys.executable, REPO / "pipelines" / "sample_cards.py", "--work", tmp_path / "work", "--dest",
                        tmp_path / "cards"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("scannet-sample", "maniskill-sample"):
        for f in ("README.md", "samples.png"):
            fresh, kept = (tmp_path / "cards" / name / f).read_bytes(), (REPO / "data_cards" / name / f).read_bytes()
            if f == "README.md":  # the cards name the absolute paths the manifests record: the build folder
                # (demo_out/ of the clone that wrote them, WORK here) and the fixture file
                fresh = fresh.replace(str(tmp_path / "work").encode(), b"WORK")
                fresh = fresh.replace(str(FIXTURES.resolve()).encode(), b"FIXTURES")
                kept = re.sub(rb"/[^\s`'\"]*?/demo_out", b"WORK", kept)
                kept = re.sub(rb"/[^\s`'\"]*?/fixtures(?=/)", b"FIXTURES", kept)
                # manifest.json records the build's absolute source folder: its size and hash follow the clone
                fresh, kept = (re.sub(rb"\| `manifest.json` \|[^\n]*", b"", x) for x in (fresh, kept))
            assert fresh == kept, f"data_cards/{name}/{f} is stale: run `python pipelines/sample_cards.py`"
