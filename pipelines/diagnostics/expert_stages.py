"""How far a state expert gets through its task: the share of held-out episodes in which each of the task's
stage flags (the boolean entries of ManiSkill's `info`: StackCube's is_cubeA_grasped, is_cubeA_on_cubeB, ...)
was ever true, next to the success rate. A progress signal for a run still at 0% success.

    python pipelines/diagnostics/expert_stages.py RUN [--checkpoint best|last] [--episodes 20] [--eval-seed 0] [--demos D]
                                          [--seeds heldout|train] [--out F.json]

RUN is a `dpr-train rl` run folder or a shipped expert (experts/<task>); episodes start from the demos'
held-out seeds (as `dpr-train eval`), in one state env, with the mean action, until success or the horizon.
`--seeds train`: from the first train demos' own seeds instead, the starts the policy was fitted on (a policy
that fails there too fails by its closed loop drifting from the demos' states, not by new scenes).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

from dpr_data.tables import print_table


def _flag(value) -> bool | None:
    """An `info` entry as a stage flag: its truth for a single env, None when it is not a boolean scalar."""
    import numpy as np
    import torch

    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, np.ndarray) and value.dtype == np.bool_ and value.size == 1:
        return bool(value.reshape(-1)[0])
    return None


def stages(run: Path, which: str, episodes: int, eval_seed: int, demos: Path | None = None,
           split: str = "heldout") -> dict:
    import torch

    from dpr_data.loaders import OnlineObservations, check_action_size
    from dpr_models.checkpoint import run_folder
    from dpr_models.devices import torch_threads
    from dpr_models.rl.envs import make_state_env
    from dpr_models.rl.evaluate import eval_seeds
    from dpr_models.rl.expert import load_state_policy, resolve

    ckpt = resolve(run, which)
    policy, cfg = load_state_policy(ckpt)
    run_dir = run_folder(ckpt)
    # else the run's --demos (a shipped expert's `dataset`: relative to its folder)
    dataset = demos or (run_dir / "dataset" if (run_dir / "dataset").is_dir() else run_dir / cfg.get("demos", "."))
    if split == "train":
        seeds = OnlineObservations(dataset, normalize=False).split_seeds("train")[:episodes]
        if not seeds:
            raise ValueError(f"{dataset}: no train trajectory records its seed")
    else:
        seeds = eval_seeds(dataset, episodes, eval_seed)
    horizon = int(cfg["max_episode_steps"])
    env = make_state_env(cfg["task"], cfg["control_mode"], horizon, cfg.get("robot"))
    names: set[str] = set()  # the env's flags, true or not
    counts: Counter[str] = Counter()  # episodes in which each was ever true
    with torch_threads(1):  # as the trainer's evaluations
        try:
            check_action_size(env, int(cfg["act_dim"]), str(ckpt))
            for seed in seeds:
                obs, info = env.reset(seed=seed, options={"reconfigure": True})
                if obs.shape[-1] != int(cfg["obs_dim"]):
                    raise ValueError(f"{ckpt}: trained on {cfg['obs_dim']}-D states, {cfg['task']} gives {obs.shape[-1]}-D")
                seen: set[str] = set()
                for _ in range(horizon):
                    with torch.no_grad():
                        a = policy.act(torch.as_tensor(obs).float().reshape(1, -1)).numpy()[0]
                    obs, _, term, trunc, info = env.step(a)
                    flags = {k: _flag(v) for k, v in info.items()}
                    names |= {k for k, v in flags.items() if v is not None}
                    seen |= {k for k, v in flags.items() if v}
                    if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
                        break
                counts.update(seen)
        finally:
            env.close()
    return {"task": cfg["task"], "checkpoint": str(ckpt), "iteration": cfg.get("iteration"), "episodes": len(seeds),
            "seeds_from": split, "eval_seed": eval_seed, "max_episode_steps": horizon, "seeds": seeds,
            "ever_true": {k: counts[k] / len(seeds) for k in sorted(names)}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="best", choices=["best", "last"])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--demos", type=Path, help="the demos whose held-out seeds to play (default: the expert's "
                    "dataset/, else the run's --demos)")
    ap.add_argument("--seeds", default="heldout", choices=["heldout", "train"],
                    help="play the held-out seeds (default) or the first train demos' own seeds")
    ap.add_argument("--out", type=Path, help="also write the result as JSON")
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown (for the README)")
    a = ap.parse_args()
    if a.episodes < 1:
        ap.error("--episodes must be at least 1")
    from dpr_data.errors import DprDataError

    try:
        res = stages(a.run, a.checkpoint, a.episodes, a.eval_seed, a.demos, a.seeds)
    except KeyError as e:
        print(f"expert_stages: error: {a.run}: its config.json has no {e} (not a dpr-train rl run?)", file=sys.stderr)
        return 1
    except (DprDataError, ValueError, OSError) as e:
        print(f"expert_stages: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 1
    print_table(["flag", "episodes ever true"], [[k, f"{v:.0%}"] for k, v in res["ever_true"].items()], a.markdown)
    which = "held-out episodes, eval seed " + str(res["eval_seed"]) if a.seeds == "heldout" else "train demos' seeds"
    print(f"({res['task']}, {res['checkpoint']} (iteration {res['iteration']}), {res['episodes']} {which}, "
          f"horizon {res['max_episode_steps']})")
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
