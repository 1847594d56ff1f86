"""The `dpr-train` command: one subcommand per config dataclass; one-line errors.

    dpr-train pretrain --data OUT --out RUN [--method dpr|moco|pixpro|...]   ResNet18 pretraining on ScanNet shards
    dpr-train bc --demos OUT/<task> --encoder RUN|FILE|scratch --out RUN    BC finetuning with online evaluation
    dpr-train eval --policy RUN [--episodes 50 --workers 2]                 success rates in ManiSkill (bc or rl runs)
    dpr-train rl --task T --demos OUT/<task> --out RUN [--algo dapg|ppo|rlpd|sac]  a state expert for collect-demos
    dpr-train dapg ...                                                       the same as dpr-train rl (its earlier name)
    dpr-train gradcam --encoder RUN|FILE --data OUT --out DIR                Grad-CAM overlays on ScanNet frames
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Union

from tyro.conf import subcommand

from dpr_data.command import cli_main
from dpr_data.loaders import DataError

from .bc.config import BCConfig, EvalConfig
from .gradcam_config import GradcamConfig
from .pretrain.config import PretrainConfig
from .rl.config import RLConfig

Command = Union[
    Annotated[PretrainConfig, subcommand("pretrain")],
    Annotated[BCConfig, subcommand("bc")],
    Annotated[EvalConfig, subcommand("eval")],
    Annotated[GradcamConfig, subcommand("gradcam")],
    Annotated[RLConfig, subcommand("rl")],
    Annotated[RLConfig, subcommand("dapg", description="The same as `dpr-train rl` (its earlier name).")],
]


def run(cmd) -> int:
    if isinstance(cmd, PretrainConfig):
        from .pretrain.train import train

        row = train(cmd)
        if row.get("nothing_to_do"):
            print(f"{cmd.out}: already trained to step {row['step']}; nothing to do (a larger --epochs or --max-steps "
                  "continues it)")
            return 0
        print(f"{cmd.out}: step {row.get('step')}, loss {row.get('loss', float('nan')):.4f}")
        return 0
    if isinstance(cmd, BCConfig):
        from .bc.train import train

        row = train(cmd)
        best = row.get("best")
        if row.get("nothing_to_do"):
            print(f"{cmd.out}: already trained to epoch {row['epoch']}; nothing to do (a larger --epochs continues it)"
                  + (f"; best success rate {best['success_rate']:.0%} (epoch {best['epoch']})" if best else ""))
            return 0
        print(f"{cmd.out}: epoch {row.get('epoch')}, train loss {row.get('train_loss', float('nan')):.4f}"
              + (f", best success rate {best['success_rate']:.0%} (epoch {best['epoch']})" if best else ""))
        return 0
    if isinstance(cmd, RLConfig):
        from .rl.train import train as train_rl

        row = train_rl(cmd)
        best = row.get("best")
        print(f"{cmd.out}: iteration {row['iteration']}, {row['env_steps']} env steps"
              + (f", best success rate {best['success_rate']:.0%} (iteration {best['iteration']}, "
                 f"{best['env_steps']} env steps)" if best else ""))
        return 0
    if isinstance(cmd, EvalConfig) and is_rl_run(cmd.policy):
        from .rl.expert import evaluate_run

        res, out = evaluate_run(cmd)
        print(f"{out}: {res['task']} success rate {res['success_rate']:.0%} ({res['success_rate_metric']}) over "
              f"{res['episodes']} episodes")
        return 0
    if isinstance(cmd, EvalConfig):
        from .bc.evaluate import dataset_of, evaluate_checkpoint, resolve_checkpoint
        from .checkpoint import run_folder, shown_checkpoint

        ckpt = resolve_checkpoint(Path(cmd.policy), cmd.checkpoint)
        run_dir = run_folder(ckpt)
        demos = cmd.demos or dataset_of(ckpt, json.loads((ckpt / "config.json").read_text()))
        out = cmd.out or run_dir / f"eval-{ckpt.name}.json"  # RUN/eval.json stays the training's best
        res = evaluate_checkpoint(ckpt, demos, cmd.evaluation, cmd.device,
                                  video_dir=out.parent / "videos" if cmd.evaluation.save_videos else None,
                                  progress=cmd.progress)
        res["checkpoint"] = shown_checkpoint(ckpt, out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
        at_end = ("episodes ended at their first success: success_once is all there is"
                  if res["success_at_end"] is None else f"at end {res['success_at_end']:.0%}")
        print(f"{out}: {res['task']} success rate {res['success_rate']:.0%} ({res['success_rate_metric']}; "
              f"{at_end}) over {res['episodes']} episodes from {res['seed_set']} seeds, "
              f"{res['env_steps_per_s']:.1f} env steps/s")
        return 0
    if isinstance(cmd, GradcamConfig):
        from .gradcam import run_gradcam

        pngs = run_gradcam(cmd)
        print(f"{cmd.out}: {len(pngs)} Grad-CAM grid(s): {', '.join(p.name for p in pngs)}")
        return 0
    raise AssertionError(cmd)


def is_rl_run(path: Path) -> bool:
    """A dpr-train rl run folder or one of its checkpoints (config.json says kind dpr-rl-expert)."""
    try:
        from .rl.config import KIND

        return json.loads((Path(path) / "config.json").read_text()).get("kind") == KIND
    except (OSError, ValueError):
        return False


def main(argv: list[str] | None = None) -> int:
    return cli_main("dpr-train", Command, run, argv=argv, errors=(ValueError, OSError, DataError),
                    interrupted="rerun with --resume to continue")


if __name__ == "__main__":
    sys.exit(main())
