"""How far a state expert gets through its task: the share of held-out episodes in which each of the task's
stage flags (the boolean entries of ManiSkill's `info`: StackCube's is_cubeA_grasped, is_cubeA_on_cubeB, ...)
was ever true, next to the success rate. A progress signal for a run still at 0% success.

    python pipelines/expert_stages.py RUN [--checkpoint best|last] [--episodes 20] [--eval-seed 0] [--out F.json]

RUN is a `dpr-train dapg` run folder or a shipped expert (experts/<task>); episodes start from the demos'
held-out seeds (as `dpr-train eval`), in one state env, with the mean action, until success or the horizon.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tables import print_table  # noqa: E402


def stages(run: Path, which: str, episodes: int, eval_seed: int) -> dict:
    import numpy as np
    import torch

    from dpr_data.maniskill.rollout import ROBOT
    from dpr_data.maniskill.runtime import make_env
    from dpr_models.rl.envs import state_obs
    from dpr_models.rl.evaluate import eval_seeds
    from dpr_models.rl.expert import load_state_policy, resolve

    ckpt = resolve(run, which)
    policy, cfg = load_state_policy(ckpt)
    run_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt
    seeds = eval_seeds(run_dir / "dataset" if (run_dir / "dataset").is_dir() else Path(cfg["demos"]), episodes,
                       eval_seed)
    horizon = int(cfg["max_episode_steps"])
    env = make_env(cfg["task"], obs_mode="state", control_mode=cfg["control_mode"], robot_uids=cfg.get("robot", ROBOT),
                   max_episode_steps=horizon, reward_mode="normalized_dense")
    torch.set_num_threads(1)  # as the trainer's evaluations
    ever: dict[str, int] = {}
    try:
        for seed in seeds:
            env.reset(seed=seed, options={"reconfigure": True})
            seen: set[str] = set()
            for _ in range(horizon):
                with torch.no_grad():
                    a = policy.act(torch.from_numpy(state_obs(env)).float()).numpy()[0]
                _, _, term, trunc, info = env.step(a)
                for k, v in info.items():
                    v = np.asarray(torch.as_tensor(v).cpu())
                    if v.dtype == bool and v.size == 1 and bool(v.reshape(-1)[0]):
                        seen.add(k)
                if bool(np.asarray(torch.as_tensor(term).cpu()).any() or np.asarray(torch.as_tensor(trunc).cpu()).any()):
                    break
            for k in seen:
                ever[k] = ever.get(k, 0) + 1
            for k in info:  # flags never seen true still get a row
                if np.asarray(torch.as_tensor(info[k]).cpu()).dtype == bool:
                    ever.setdefault(k, 0)
    finally:
        env.close()
    return {"task": cfg["task"], "checkpoint": str(ckpt), "iteration": cfg.get("iteration"), "episodes": len(seeds),
            "eval_seed": eval_seed, "max_episode_steps": horizon, "seeds": seeds,
            "ever_true": {k: ever[k] / len(seeds) for k in sorted(ever)}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="best", choices=["best", "last"])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="also write the result as JSON")
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown (for the README)")
    a = ap.parse_args()
    if a.episodes < 1:
        ap.error("--episodes must be at least 1")
    try:
        res = stages(a.run, a.checkpoint, a.episodes, a.eval_seed)
    except (ValueError, OSError) as e:
        print(f"expert_stages: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 1
    print_table(["flag", "episodes ever true"], [[k, f"{v:.0%}"] for k, v in res["ever_true"].items()], a.markdown)
    print(f"({res['task']}, {res['checkpoint']} (iteration {res['iteration']}), {res['episodes']} held-out episodes, "
          f"eval seed {res['eval_seed']}, horizon {res['max_episode_steps']})")
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
