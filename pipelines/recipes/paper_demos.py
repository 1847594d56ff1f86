"""The paper's demonstration set, as one recipe.

    python pipelines/recipes/paper_demos.py OUT [--workers 8] [--scale 0.01] [--ms2-dir DIR] [--ycb-expert rl:RUN]
                                        [--motion-planning]

- PickCube-v1 1000 and StackCube-v1 1000 trajectories by the state experts shipped in experts/<task>/ (the
  paper's data came from DAPG experts; see the README for how ours were trained and how well each succeeds:
  a weaker expert may take more attempts: up to 3 x N / the success rate its run evaluated), or by ManiSkill's motion
  planner with --motion-planning or where no expert is shipped.
- PickSingleYCB-v1 6500, when the YCB assets are in MS_ASSET_DIR and an expert is given (--ycb-expert
  rl:RUN or policy:PATH: ManiSkill 3.0.1 ships no motion-planning solution for it); otherwise
  reported and skipped.
- Fill-v0, Hang-v0, Excavate-v0 (190 motion-planned trajectories each) from ManiSkill 2 files replayed with
  ManiSkill 2's own tool (`python -m mani_skill2.trajectory.replay_trajectory -o rgbd -c pd_ee_delta_pose`
  on a CUDA machine): give their folder as --ms2-dir, holding one `<Task>*.h5` per task (several are an error).
Every task is split 8/1/1 by trajectory. `--scale` shrinks every count for a trial run. Reruns resume.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dpr_data.errors import DprDataError
from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos
from dpr_models.shipped import expert_for

COLLECT = {"PickCube-v1": 1000, "StackCube-v1": 1000, "PickSingleYCB-v1": 6500}
MS2_SOFT_BODY = ("Fill-v0", "Hang-v0", "Excavate-v0")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--ms2-dir", type=Path)
    ap.add_argument("--ycb-expert", help="rl:RUN or policy:PATH of a PickSingleYCB-v1 expert")
    ap.add_argument("--motion-planning", action="store_true", help="ManiSkill's planner even where an expert is shipped")
    a = ap.parse_args()
    failed = 0
    for task, n in COLLECT.items():
        expert = ("motion-planning" if a.motion_planning else expert_for(task)) or "motion-planning"
        if task == "PickSingleYCB-v1":
            expert = a.ycb_expert or expert_for(task)
            if not expert:
                print(f"{task}: skipped: ManiSkill ships no motion-planning solution for it; give --ycb-expert "
                      "rl:RUN", file=sys.stderr)
                continue
        try:
            m = collect_demos(CollectDemosConfig(task=task, out=a.out, num_trajectories=max(1, round(n * a.scale)),
                                                 workers=a.workers, expert=expert))
            print(f"{task}: {m.model_extra['trajectories']} trajectories, success rate {m.model_extra['success_rate']:.0%}")
        except DprDataError as e:
            print(f"{task}: failed: {e}", file=sys.stderr)
            failed += 1
    for task in MS2_SOFT_BODY:
        files = sorted(a.ms2_dir.glob(f"{task}*.h5")) if a.ms2_dir else []
        if not files:
            print(f"{task}: no ManiSkill 2 file given (--ms2-dir); skipped", file=sys.stderr)
            continue
        if len(files) > 1:
            print(f"{task}: several files in {a.ms2_dir} ({', '.join(f.name for f in files)}); keep one", file=sys.stderr)
            failed += 1
            continue
        try:
            m = convert_demos(ConvertDemosConfig(file=files[0], out=a.out, depth=True))
            print(f"{task}: {m.model_extra['trajectories']} trajectories converted from {files[0]}")
        except DprDataError as e:
            print(f"{task}: {e}", file=sys.stderr)
            failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
