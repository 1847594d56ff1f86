"""`dpr-data bench-loader` on real shards: it reports every stage and exits 0; bad paths are one line."""

from __future__ import annotations

import subprocess
import sys

from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig


def test_bench_loader_reports_stages(sample_source, tmp_path):
    out = tmp_path / "o"
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=1, workers=1, progress=False))
    r = subprocess.run([sys.executable, "-m", "dpr_data.cli", "bench-loader", str(out), "--kind", "pretrain",
                        "--workers", "1", "--batch-size", "4", "--batches", "3", "--resolution", "64"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    for word in ("samples/s", "first batch after", "peak RSS"):
        assert word in r.stdout
    import re

    from dpr_data.loaders.doctor import PRETRAIN_STAGES

    stages = {m[0]: (float(m[1]), float(m[2])) for m in re.findall(r"^\s+(\S.*?)\s{2,}([\d.]+) ms\s+([\d.]+)%",
                                                                  r.stdout, re.M)}
    assert set(stages) == set(PRETRAIN_STAGES), r.stdout  # every step of the transform, timed apart
    assert all(ms > 0 for ms, _ in stages.values()) and abs(sum(pct for _, pct in stages.values()) - 100) < 0.5
    rates = [float(x) for x in re.findall(r"([\d.]+) samples/s", r.stdout)]
    assert rates and all(x > 0 for x in rates), r.stdout
    r = subprocess.run([sys.executable, "-m", "dpr_data.cli", "bench-loader", str(tmp_path / "nope")],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr and "manifest.json: missing" in r.stderr


def test_resolution_changes_between_epochs(sample_source, tmp_path):
    from dpr_data.loaders import pretrain_loader

    out = tmp_path / "o"
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=2, workers=1, progress=False))
    L = pretrain_loader(out, "train", batch_size=2, resolution=112)
    assert next(iter(L))["depth1"].shape[-1] == 4
    L.set_epoch(1)
    L.transform.resolution = 224
    b = next(iter(L))
    assert b["view1"].shape[-1] == 224 and b["depth1"].shape[-1] == 7
