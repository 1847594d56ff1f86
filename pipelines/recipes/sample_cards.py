"""Regenerate the cards of the built-in sample datasets in data_cards/.

    python pipelines/recipes/sample_cards.py [--work demo_out] [--dest data_cards] [--demos-file FILE.h5]

- scannet-sample: the procedural ScanNet-layout sample (`dpr-data make-sample`, defaults) built with
  `dpr-data build-scannet` defaults, exactly as `make demo` does (an existing WORK/scannet is reused).
- maniskill-sample: the ManiSkill 2 PickCube-v0 fixture converted with `dpr-data convert-demos` defaults.
Each card is written next to its build (so the build can be published) and copied with its samples.png
to DEST/<name>/. The cards show paths as the manifests record them (absolute); reruns give the same card text and preview pixels.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from dpr_data.cards.card import CARD_NAME, PREVIEW_NAME, write_card
from dpr_data.cards.check import check_card
from dpr_data.errors import DprDataError
from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from dpr_data.scannet.sample import make_sample

REPO = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("DPR_SHARED", REPO.parent / "shared"))
DEMOS_FILE = SHARED / "fixtures" / "maniskill2" / "PickCube-v0.rgbd.pd_ee_delta_pose.h5"


def build_samples(work: Path, demos_file: Path) -> dict[str, Path]:
    """The sample builds (made or resumed): {card name: build folder}."""
    source = work / "source"
    if not (source / "scans").is_dir():
        make_sample(source, progress=False)
    report = build_scannet(BuildScanNetConfig(source=source, out=work / "scannet", progress=False))
    if not report.ok:
        raise DprDataError(f"{work / 'scannet'}: " + "; ".join(report.errors))
    m = convert_demos(ConvertDemosConfig(file=demos_file, out=work / "demos", progress=False))
    return {"scannet-sample": work / "scannet", "maniskill-sample": work / "demos" / m.model_extra["task"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--work", type=Path, default=REPO / "demo_out", help="where the sample builds live")
    ap.add_argument("--dest", type=Path, default=REPO / "data_cards", help="where the cards are copied")
    ap.add_argument("--demos-file", type=Path, default=DEMOS_FILE, help="the ManiSkill trajectory file")
    a = ap.parse_args()
    work, dest, demos_file = a.work.absolute(), a.dest.absolute(), a.demos_file.absolute()
    os.chdir(REPO)
    # given relatively (../shared/fixtures/... in every clone beside it), so index.parquet's per-trajectory
    # `source` column, and with it the index's checksum in the card, is the same in every clone
    demos_file = Path(os.path.relpath(demos_file))
    try:
        for name, out in build_samples(work, demos_file).items():
            write_card(out)
            problems = check_card(out)
            if problems:
                raise DprDataError("; ".join(problems))
            (dest / name).mkdir(parents=True, exist_ok=True)
            for f in (CARD_NAME, PREVIEW_NAME):
                shutil.copyfile(out / f, dest / name / f)
            print(f"{dest / name / CARD_NAME}: from {out}")
    except DprDataError as e:
        print(f"sample_cards: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
