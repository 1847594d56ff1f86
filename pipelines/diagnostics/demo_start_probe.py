"""How close to a demo's success a state policy has to start to succeed: episodes begun in a replayed demo's own
simulator state K steps before its first success, with the policy's mean action. Tells a warm start that
fails at the task's end (StackCube: never letting cube A go) from one that fails earlier on.

    python pipelines/diagnostics/demo_start_probe.py RUN [--checkpoint 000000|best|last] [--offsets 1,3,6,10,30]
                                             [--demos 10] [--steps 60] [--replay] [--out F.json] [--markdown]

RUN is a `dpr-train rl` run folder (its demos.safetensors, replayed with --demo-resets' states). The demos are
its first --demos train demos; an episode succeeds if the task reports success within --steps steps.
--replay acts with the demo's own recorded actions instead, a control: every start then succeeds after its K
steps (or a step or two early: a state set mid-episode is not bit-exact, contacts settle anew).
It also prints how well the policy's mean action fits the demos' actions on all of the run's demo transitions,
per action dimension (the demos' std, the RMSE, R²): a policy that fits its demos well and still fails from
them fails by its closed loop, not by underfitting.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dpr_data.tables import print_table


def probe(run: Path, checkpoint: str, offsets: list[int], demos: int, steps: int, replay: bool = False) -> dict:
    import numpy as np
    import torch

    from dpr_data.loaders import check_action_size
    from dpr_models.devices import torch_threads
    from dpr_models.rl.demos import DemoTransitions
    from dpr_models.rl.envs import make_state_env
    from dpr_models.rl.expert import load_state_policy

    ckpt = run / "checkpoints" / checkpoint
    if not ckpt.is_dir():
        raise ValueError(f"{ckpt}: no such checkpoint")
    policy, cfg = load_state_policy(ckpt.resolve())
    cache = run / "demos.safetensors"
    from safetensors import SafetensorError

    try:
        d = DemoTransitions.load(cache)
    except (OSError, KeyError, ValueError, SafetensorError) as e:
        raise ValueError(f"{cache}: unreadable ({type(e).__name__}: {e})") from None
    if d.states is None:
        raise ValueError(f"{cache}: holds no simulator states (replayed before --demo-resets existed)")
    with torch.no_grad():
        fitted = torch.cat([policy.act(d.obs[i:i + 8192]) for i in range(0, len(d), 8192)])
    err = ((fitted - d.actions) ** 2).mean(0)
    var = d.actions.var(0, unbiased=False)
    fit = [{"dim": j, "demo_std": float(var[j].sqrt()), "rmse": float(err[j].sqrt()),
            "r2": float(1 - err[j] / var[j]) if var[j] > 0 else None} for j in range(d.actions.shape[1])]
    first = d.first_steps()
    ends = np.append(first[1:], len(d))
    picked = list(range(min(demos, len(first))))
    env = make_state_env(cfg["task"], cfg["control_mode"], steps + 1, cfg.get("robot"))
    rows = []
    try:
        with torch_threads(1):
            check_action_size(env, int(cfg["act_dim"]), str(ckpt))
            env.reset(seed=0)
            for k in offsets:
                ok = tried = 0
                taken = []  # steps to success of each start that succeeded
                for j in picked:
                    success_step = int(np.flatnonzero(d.terminated[first[j]:ends[j]].numpy())[0])
                    i = first[j] + success_step - k + 1  # k actions before the demo's success
                    if i < first[j]:
                        continue  # the demo is shorter than that
                    tried += 1
                    env.reset(seed=0)  # the time limit's counter; the scene is then moved to the demo's state
                    env.unwrapped.set_state(d.states[i][None])
                    obs = d.obs[i][None]
                    for t in range(steps):
                        if replay:
                            a = d.actions[min(i + t, ends[j] - 1)][None]
                        else:
                            with torch.no_grad():
                                a = policy.act(obs)
                        obs, _, _, _, info = env.step(a)
                        obs = torch.as_tensor(obs).float()
                        if bool(torch.as_tensor(info["success"]).reshape(-1)[0]):
                            ok += 1
                            taken.append(t + 1)
                            break
                rows.append({"steps_before_success": k, "demos": tried, "succeeded": ok, "steps_taken": taken})
    finally:
        env.close()
    return {"task": cfg["task"], "checkpoint": str(ckpt), "actor": "demo actions" if replay else "mean action",
            "steps": steps, "rows": rows, "fit": fit, "transitions": len(d)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="000000", help="a checkpoint name: 000000 (the warm start), best, last")
    ap.add_argument("--offsets", default="1,3,6,10,30", help="steps before each demo's success, comma-separated")
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--replay", action="store_true", help="act with the demos' own actions (a control)")
    ap.add_argument("--out", type=Path, help="also write the result as JSON")
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown (for the README)")
    a = ap.parse_args(argv)
    try:
        offsets = [int(x) for x in a.offsets.split(",")]
    except ValueError:
        ap.error(f"--offsets: comma-separated step counts, got {a.offsets!r}")
    if min(offsets) < 1 or a.demos < 1 or a.steps < 1:
        ap.error("--offsets, --demos and --steps must be at least 1")
    from dpr_data.errors import DprDataError

    try:
        res = probe(a.run, a.checkpoint, offsets, a.demos, a.steps, a.replay)
    except (DprDataError, ValueError, OSError) as e:
        print(f"demo_start_probe: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 1
    print_table(["steps before success", "succeeded"],
                [[r["steps_before_success"], f"{r['succeeded']} of {r['demos']}"] for r in res["rows"]], a.markdown)
    print(f"({res['task']}, {res['checkpoint']}, {res['actor']}, up to {res['steps']} steps)")
    print_table(["action dim", "demos' std", "RMSE", "R²"],
                [[f["dim"], f"{f['demo_std']:.4f}", f"{f['rmse']:.4f}", "-" if f["r2"] is None else f"{f['r2']:.3f}"]
                 for f in res["fit"]], a.markdown)
    print(f"(the policy's mean action against the demos' on all {res['transitions']} demo transitions)")
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
