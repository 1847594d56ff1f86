"""`dpr-train dapg`: a state expert from demos: BC warm start, then DAPG (PPO + decaying demo term) or RLPD
(SAC with demos in every batch), evaluated on held-out seeds, checkpointed every iteration.

    RUN/config.json          the resolved config (+ obs_dim, act_dim, control_mode, robot, demo counts)
    RUN/metrics.csv, tb/     per iteration: env_steps, seconds, train return and success, success_rate (held-out,
                             when evaluated), demo_weight, losses; iteration 0 is the BC warm start alone
    RUN/evals/iter-NNNNNN.json  each evaluation; RUN/eval.json the best
    RUN/demos.safetensors    the replayed demo transitions (a resume never replays again)
    RUN/buffer/NNNNNN.safetensors  (rlpd, sac) each iteration's online transitions: the replay survives a resume
    RUN/checkpoints/NNNNNN/  policy.safetensors (policy + observation normaliser: what the expert loads),
                             config.json, training.safetensors, optimizers, rng, state.json; `last` and `best`
                             are symlinks; `last` moves only once an iteration is whole
    RUN/dataset/             the demos' manifest, stats and index (held-out seeds; the run outlives the shards)
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import shutil
import time
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from dpr_data.shards.manifest import write_json_atomic

from ..checkpoint import (
    keep_dataset_metadata,
    link,
    load_optimizer_tensors,
    optimizer_tensors,
    prune_checkpoints,
    refuse_other_run,
    resume_mismatch,
)
from ..devices import resolve_device
from . import ppo
from .config import RESUMABLE, RLConfig, resolve_activation, resolve_policy_lr
from .curriculum import ReverseCurriculum
from .demos import DemoTransitions, check_demos, replay_demos
from .envs import ROBOT, DemoStarts, make_envs
from .evaluate import eval_seeds, run_eval
from .networks import GaussianPolicy, NonFinite, ValueNet
from .sac import FIELDS, SAC, Replay

log = logging.getLogger(__name__)
KIND = "dpr-rl-expert"  # config.json's kind: what eval, collect-demos and --resume recognise
METRICS = ("iteration", "env_steps", "seconds", "episodes", "return", "train_success", "success_rate", "demo_weight",
           "demo_episodes", "demo_start_success", "curriculum_remaining",
           "bc_loss", "pg_loss", "value_loss", "demo_loss", "entropy", "approx_kl", "critic_loss", "actor_loss", "alpha",
           "env_steps_per_s")


def _cpu(sd: dict) -> dict:
    return {k: v.detach().contiguous().cpu() for k, v in sd.items()}


class Learner:
    """The networks and optimizers of one algorithm, with their (de)serialisation."""

    def __init__(self, cfg: RLConfig, obs_dim: int, act_dim: int, device: torch.device):
        self.cfg = cfg
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden, squash=not cfg.on_policy,
                                     init_log_std=cfg.init_log_std, activation=cfg.activation).to(device)
        if cfg.on_policy:
            self.value = ValueNet(obs_dim, cfg.hidden).to(device)
            # the policy's group first: the saved state is by parameter index, the same as with one group
            self.opt = torch.optim.Adam([{"params": list(self.policy.parameters()), "lr": cfg.actor_lr},
                                         {"params": list(self.value.parameters())}], lr=cfg.lr, eps=1e-5)
            self.sac = None
        else:
            self.sac = SAC(self.policy, obs_dim, act_dim, cfg)

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"value": self.value} if self.sac is None else self.sac.modules()

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt} if self.sac is None else self.sac.optimizers()

    def training_tensors(self) -> dict[str, torch.Tensor]:
        t = {f"{n}.{k}": v for n, m in self.modules().items() for k, v in _cpu(m.state_dict()).items()}
        if self.sac is not None:
            t["log_alpha"] = self.sac.log_alpha.detach().cpu().reshape(1)
        for n, o in self.optimizers().items():
            t.update({f"optim.{n}.{k}": v for k, v in optimizer_tensors(o).items()})
        return t

    def load_training(self, t: dict[str, torch.Tensor], updates: int) -> None:
        for n, m in self.modules().items():
            m.load_state_dict({k[len(n) + 1:]: v for k, v in t.items() if k.startswith(f"{n}.")})
        for n, o in self.optimizers().items():
            load_optimizer_tensors(o, {k[len(f"optim.{n}."):]: v for k, v in t.items() if k.startswith(f"optim.{n}.")})
        if self.sac is not None:
            with torch.no_grad():
                self.sac.log_alpha.copy_(t["log_alpha"].reshape(()))
            self.sac.updates = updates

    def finite(self) -> bool:
        ps = [*self.policy.parameters(), *self.policy.buffers(), *(p for m in self.modules().values() for p in m.parameters())]
        return all(bool(torch.isfinite(p).all()) for p in ps)


def bc_warm_start(policy: GaussianPolicy, demos: DemoTransitions, cfg: RLConfig, device: torch.device,
                  gen: torch.Generator) -> float:
    """Fit the policy's mean action to the demos' actions (squared error); the std is left at exp(init_log_std),
    so exploration starts where RL expects it. Returns the last epoch's loss."""
    params = [p for n, p in policy.named_parameters() if n != "log_std"]
    opt = torch.optim.Adam(params, lr=1e-3)
    policy.set_exploration(cfg.init_log_std)
    obs, act = demos.obs.to(device), demos.actions.to(device)
    n, bs = len(obs), min(cfg.bc_batch_size, len(obs))
    loss_v = float("nan")
    for _ in tqdm(range(cfg.bc_epochs), desc="bc warm start", unit="epoch", disable=not cfg.progress,
                  dynamic_ncols=True, leave=False):
        perm = torch.randperm(n, generator=gen).to(device)
        total = 0.0
        for s in range(0, n, bs):
            idx = perm[s:s + bs]
            loss = policy.demo_mse(obs[idx], act[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        loss_v = total / n
    return loss_v


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _load(path: Path, hint: str = "") -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise ValueError(f"{path}: unreadable ({e}){hint}") from None


# What a run made before an option existed did, as that option's value: such a run resumes only with it.
LEGACY = {"demo_resets": 0.0, "demo_reset_mode": "uniform", "demo_horizon_ratio": 0.0, "demo_horizon_min": 0,
          "demo_reset_trajectories": 0, "demo_until": "success", "policy_activation": "auto", "value_warmup": 0, "policy_lr": 0.0}
RESOLVED = ("policy_activation", "policy_lr")  # compared as they resolve (_comparable)
REPLAY_OPTIONS = ("task", "demos", "control_mode", "demo_until")  # what shapes RUN/demos.safetensors
DEMO_RESET_OPTIONS = ("demo_reset_mode", "demo_horizon_ratio", "demo_horizon_min", "reverse_step", "reverse_threshold",
                      "reverse_window", "demo_reset_trajectories")


def _comparable(cfg: dict) -> dict:
    """`cfg` as --resume compares it: LEGACY filled in, the defaults that stand for another option's value
    resolved (`auto` and an explicit `tanh` are the same PPO network, a --policy-lr of 0 and one equal to --lr
    the same optimiser), the options that change nothing left out."""
    cfg = {**LEGACY, **cfg}
    if "algo" in cfg:
        cfg["policy_activation"] = resolve_activation(cfg["policy_activation"], cfg["algo"])
    if "lr" in cfg:
        cfg["policy_lr"] = resolve_policy_lr(cfg["policy_lr"], cfg["lr"])
    if not cfg["demo_resets"]:  # without demo resets their other options change nothing
        cfg = {k: v for k, v in cfg.items() if k not in DEMO_RESET_OPTIONS}
    elif not cfg["demo_horizon_ratio"]:  # nor the shortest time limit without time limits
        cfg.pop("demo_horizon_min")
    return cfg


def _check_resume(saved: dict, now: dict, where: Path, only: tuple[str, ...] | None = None) -> None:
    """Options that must match on --resume (the run folder itself may have moved: `out` is not compared); `only`:
    just these."""
    raw = {k: ({**LEGACY, **saved}.get(k), {**LEGACY, **now}.get(k)) for k in RESOLVED}
    saved, now = _comparable(saved), _comparable(now)
    if only is not None:
        saved = {k: v for k, v in saved.items() if k in only}
    # an option given alike that resolves apart follows another (--algo, --lr), which is named itself
    resumable = (*RESUMABLE, *(k for k, (a, b) in raw.items() if a == b))
    changed = resume_mismatch(saved, now, resumable, paths=("demos",))
    if changed:
        raise ValueError(f"{where}: --resume with changed options ({'; '.join(changed)}); rerun with the run's options "
                         "or choose another --out")


def _save(ckpts: Path, name: str, learner: Learner, config: dict, state: dict, gen: torch.Generator) -> Path:
    d = ckpts / name
    tmp = ckpts / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(_cpu(learner.policy.state_dict()), str(tmp / "policy.safetensors"))
    save_file(learner.training_tensors(), str(tmp / "training.safetensors"))
    save_file({"torch": torch.get_rng_state(), "sampler": gen.get_state()}, str(tmp / "rng.safetensors"))
    (tmp / "config.json").write_text(json.dumps(config, indent=1, sort_keys=True))
    (tmp / "state.json").write_text(json.dumps(state, indent=1, sort_keys=True))
    shutil.rmtree(d, ignore_errors=True)
    os.replace(tmp, d)
    return d


def _row(**kw) -> dict:
    return {k: ("" if kw.get(k) is None else kw.get(k)) for k in METRICS}


def train(cfg: RLConfig) -> dict:
    """Run (or resume) training; returns the last metrics row (with `best`)."""
    device = resolve_device(cfg.device)
    if cfg.sim_backend == "physx_cuda" and device.type != "cuda":
        raise ValueError("--sim-backend physx_cuda trains on the GPU: pass --device cuda (or auto on a CUDA machine)")
    out, ckpts = Path(cfg.out), Path(cfg.out) / "checkpoints"
    refuse_other_run(out, "rl")
    control_mode = check_demos(Path(cfg.demos), cfg.task, cfg.control_mode)
    state = None
    if cfg.resume:
        now = {**cfg.to_json(), "control_mode": control_mode}
        prior = _read_json(out / "config.json")
        if (ckpts / "last").exists():
            saved = _read_json(ckpts / "last" / "config.json")
            if saved is None or saved.get("kind") != KIND:
                raise ValueError(f"{out}: not a dpr-train dapg run (its checkpoints/last has no dapg config)")
            _check_resume(saved, now, out)
            state = _read_json(ckpts / "last" / "state.json")
            if state is None:
                raise ValueError(f"{ckpts / 'last' / 'state.json'}: missing or unreadable")
        elif prior is not None and prior.get("kind") == KIND:
            # stopped before its first checkpoint: it starts again in place, with the replayed demos it has (their
            # options must match; the others may change, as nothing was trained)
            _check_resume(prior, now, out, only=REPLAY_OPTIONS)
        else:
            raise ValueError(f"{ckpts / 'last'}: no checkpoint to resume from")
    elif out.exists() and any(out.iterdir()):
        raise ValueError(f"{out}: not empty; pass --resume to continue a run or choose another --out")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    if state is None:  # the options first (completed once the envs are up): a start that fails after it resumes
        write_json_atomic(out / "config.json", {**cfg.to_json(), "control_mode": control_mode, "kind": KIND})
    keep_dataset_metadata(Path(cfg.demos), out / "dataset")
    demo_file = out / "demos.safetensors"
    if demo_file.exists():
        try:
            demos = DemoTransitions.load(demo_file, cfg.demo_until)
        except (OSError, SafetensorError, KeyError, ValueError) as e:
            raise ValueError(f"{demo_file}: unreadable ({e}); delete it to replay the demos again") from None
    else:
        demos = replay_demos(Path(cfg.demos), cfg.task, control_mode, cfg.progress, cfg.demo_until,
                             workers=cfg.workers if cfg.sim_backend == "physx_cpu" else 1)
        demos.save(demo_file)
    starts = None
    if cfg.demo_resets > 0:
        if demos.states is None:
            raise ValueError(f"{demo_file}: holds no simulator states (replayed before --demo-resets existed); start a "
                             "new run with --demo-resets (it replays the demos' shards)")
        k = cfg.demo_reset_trajectories
        if k > demos.trajectories:
            raise ValueError(f"--demo-reset-trajectories {k}: only {demos.trajectories} of the {demos.replayed} train "
                             f"demos in {cfg.demos} replayed to success")
        idx, first = demos.start_steps(k or demos.trajectories)
        starts = DemoStarts(demos.states.numpy()[idx], demos.obs.numpy()[idx], first, cfg.demo_resets,
                            reverse=cfg.demo_reset_mode == "reverse", horizon_ratio=cfg.demo_horizon_ratio,
                            horizon_min=cfg.demo_horizon_min)
    curriculum = None
    if starts is not None and starts.reverse:
        curriculum = ReverseCurriculum(starts.lengths, cfg.reverse_step, cfg.reverse_threshold, cfg.reverse_window)
    threads = torch.get_num_threads()
    if cfg.sim_backend == "physx_cpu":  # the learner takes one core, the env processes the others (and a
        torch.set_num_threads(1)        # caller in the same process gets its thread count back at the end)
    envs = None
    eval_envs = None
    try:
        envs = make_envs(cfg.task, control_mode, cfg.max_episode_steps, cfg.envs, cfg.sim_backend, device, starts=starts)
        if envs.obs_dim != demos.obs.shape[1] or envs.act_dim != demos.actions.shape[1]:
            raise ValueError(f"{cfg.demos}: demo states/actions are {demos.obs.shape[1]}/{demos.actions.shape[1]}-D, the "
                             f"env's {envs.obs_dim}/{envs.act_dim}-D")
        config = {**cfg.to_json(), "control_mode": control_mode, "robot": ROBOT, "obs_dim": envs.obs_dim,
                  "act_dim": envs.act_dim, "squash": not cfg.on_policy, "activation": cfg.activation, "demo_trajectories": demos.trajectories,
                  "demo_transitions": len(demos), "kind": KIND}
        write_json_atomic(out / "config.json", config)
        learner = Learner(cfg, envs.obs_dim, envs.act_dim, device)
        replay = None if cfg.on_policy else Replay(cfg.buffer_size, envs.obs_dim, envs.act_dim)
        buf_dir = out / "buffer"
        if state is not None:
            last = (ckpts / "last").resolve()
            learner.policy.load_state_dict(_load(last / "policy.safetensors"))
            learner.load_training(_load(last / "training.safetensors"), state.get("updates", 0))
            rng = _load(last / "rng.safetensors")
            torch.set_rng_state(rng["torch"])
            gen.set_state(rng["sampler"])
            if replay is not None and buf_dir.is_dir():
                for f in sorted(buf_dir.glob("*.safetensors")):
                    if int(f.stem) > state["iteration"]:
                        f.unlink()  # the killed iteration's transitions: redone
                    else:
                        replay.add(**_load(f, "; delete it and the checkpoints after it, or start a new run"))
            if curriculum is not None and "curriculum" in state:
                try:
                    curriculum.load_state_dict(state["curriculum"])
                except (KeyError, TypeError, ValueError) as e:
                    raise ValueError(f"{last / 'state.json'}: {e}") from None
            best = state.get("best")
            if best is not None:  # a kill between `last` and `best` moving: both as the state says
                link(ckpts, "best", best["checkpoint"])
                if (out / "evals" / f"iter-{best['iteration']:06d}.json").exists():
                    shutil.copyfile(out / "evals" / f"iter-{best['iteration']:06d}.json", out / "eval.json")
        else:
            shutil.rmtree(buf_dir, ignore_errors=True)  # a start over in place: no stale transitions
        seeds = eval_seeds(out / "dataset", cfg.eval_episodes)
        from torch.utils.tensorboard import SummaryWriter

        tb = SummaryWriter(str(out / "tb"))
        kept = []
        if state is not None and (out / "metrics.csv").exists():
            with open(out / "metrics.csv", newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["iteration"]) <= state["iteration"]]
        tmp = out / ".metrics.csv.tmp"  # the rows kept, replaced atomically, then appended to
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, METRICS)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, out / "metrics.csv")
        metrics_file = open(out / "metrics.csv", "a", newline="")
        writer = csv.DictWriter(metrics_file, METRICS)

        def evaluate(k: int) -> dict:
            nonlocal eval_envs
            if eval_envs is None:
                n = cfg.eval_workers if cfg.sim_backend == "physx_cpu" else cfg.eval_episodes
                eval_envs = make_envs(cfg.task, control_mode, cfg.max_episode_steps, n, cfg.sim_backend, device)
            res = run_eval(learner.policy, eval_envs, seeds, device, cfg.max_episode_steps, cfg.progress)
            res.update(task=cfg.task, iteration=k, algo=cfg.algo)
            (out / "evals").mkdir(exist_ok=True)
            write_json_atomic(out / "evals" / f"iter-{k:06d}.json", res)
            return res

        def finish(k: int, row: dict, st: dict, last: bool) -> dict:
            """Evaluate (if due), checkpoint, log; `last` moves to k only when all of it is written."""
            name = f"{k:06d}"
            if not learner.finite():
                raise NonFinite(f"iteration {k}: a network weight became non-finite; stopped, {ckpts / 'last'} is intact")
            res = None
            if cfg.evaluates(k, last):
                res = evaluate(k)
                row["success_rate"] = res["success_rate"]
                if st["best"] is None or res["success_rate"] > st["best"]["success_rate"]:
                    st["best"] = {"iteration": k, "checkpoint": name, "success_rate": res["success_rate"],
                                  "env_steps": st["env_steps"]}
                else:
                    res = None
            _save(ckpts, name, learner, {**config, "iteration": k}, st, gen)
            writer.writerow(_row(**row))
            metrics_file.flush()
            for key, v in row.items():
                if key != "iteration" and isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
                    tb.add_scalar(f"rl/{key}", v, st["env_steps"])
            link(ckpts, "last", name)
            if res is not None:  # a new best, once the iteration is whole (a resume re-links it from the state)
                link(ckpts, "best", name)
                write_json_atomic(out / "eval.json", res)
            prune_checkpoints(ckpts, cfg.keep_checkpoints, linked=("last", "best"))
            return row

        t_start = time.perf_counter()
        if state is None:  # iteration 0: the BC warm start alone (the cheapest end-to-end check)
            if cfg.warm_start or not cfg.online_norm:
                learner.policy.norm.update(demos.obs.to(device))  # the statistics the warm start is fitted under
            bc = bc_warm_start(learner.policy, demos, cfg, device, gen) if cfg.warm_start else None
            state = {"iteration": 0, "env_steps": 0, "seconds": time.perf_counter() - t_start, "best": None, "updates": 0,
                     "episodes": 0}
            row = finish(0, {"iteration": 0, "env_steps": 0, "seconds": state["seconds"], "bc_loss": bc,
                             "demo_weight": cfg.demo_weight_at(0)}, state, last=False)
            log.info("bc warm start: %s", row)
        t_base = time.perf_counter() - state["seconds"]
        if curriculum is not None:
            envs.set_demo_pointers(curriculum.pointers)
        obs = envs.reset([int(torch.randint(2**31 - 1, (1,), generator=gen)) + i for i in range(envs.num_envs)])
        per_env = max(1, cfg.steps_per_iteration // envs.num_envs)
        bar = tqdm(total=cfg.total_env_steps, initial=min(state["env_steps"], cfg.total_env_steps), unit="step",
                   desc=f"{cfg.algo} {cfg.task}", disable=not cfg.progress, dynamic_ncols=True)
        row: dict = {}
        running_ret = torch.zeros(envs.num_envs, dtype=torch.float64)  # returns of the episodes in progress
        roll = {"obs": obs, "pending": 0.0}

        def on_policy_iteration(k: int, w: float, on_step) -> dict:
            batch, roll["obs"] = ppo.collect(learner.policy, learner.value, envs, roll["obs"], per_env, cfg.gamma, on_step)
            stats = ppo.update(learner.policy, learner.value, learner.opt, batch, cfg, w, demos, gen,
                               policy_frozen=cfg.policy_frozen(k))
            # after the update: its ratios compare log-probabilities under the normaliser of the rollout
            if cfg.online_norm:
                learner.policy.norm.update(batch.obs.reshape(-1, batch.obs.shape[-1]))
            return stats

        def off_policy_iteration(k: int, w: float, on_step) -> dict:
            chunk = {f: [] for f in FIELDS}
            sums: dict = {}
            n_upd = 0
            half = cfg.batch_size // 2 if cfg.uses_demo_batches else 0
            for _ in range(per_env):
                obs = roll["obs"]
                with torch.no_grad():
                    a, _ = learner.policy.sample_squashed(obs)
                if not torch.isfinite(a).all():
                    raise NonFinite("the policy's action became non-finite")
                envs.step_async(a)  # the env steps while the learner updates
                if replay.size >= cfg.learning_starts:
                    roll["pending"] += envs.num_envs * cfg.updates_per_step
                    while roll["pending"] >= 1.0:
                        b = replay.sample(cfg.batch_size - half, gen)
                        demo_b = None
                        if half or w > 0:
                            j = torch.randint(len(demos), (max(half, cfg.batch_size // 2),), generator=gen)
                            demo_b = {f: getattr(demos, f)[j] for f in FIELDS}  # the BC term: the expert's actions
                        if half:  # the critic's half: the transitions as they happened (DART demos: stepped actions)
                            b = {f: torch.cat([b[f], demos.transitions(f)[j[:half]]]) for f in FIELDS}
                        for key, v in learner.sac.update(b, demo_b, w).items():
                            sums[key] = sums.get(key, 0.0) + v
                        n_upd += 1
                        roll["pending"] -= 1.0
                st = envs.step_wait()
                on_step(st)
                t = {"obs": obs, "actions": a, "rewards": st.reward, "next_obs": st.final_obs, "terminated": st.terminated}
                for f in FIELDS:
                    chunk[f].append(t[f].detach().cpu())
                replay.add(**t)
                roll["obs"] = st.obs
            chunk = {f: torch.cat(v) for f, v in chunk.items()}
            if cfg.online_norm:
                learner.policy.norm.update(chunk["obs"].to(device))
            buf_dir.mkdir(exist_ok=True)  # this iteration's transitions, for a resume (atomic)
            save_file({f: v.contiguous() for f, v in chunk.items()}, str(buf_dir / f".{k:06d}.tmp"))
            os.replace(buf_dir / f".{k:06d}.tmp", buf_dir / f"{k:06d}.safetensors")
            state["updates"] = learner.sac.updates
            return {key: v / max(1, n_upd) for key, v in sums.items()}

        while state["env_steps"] < cfg.total_env_steps:
            k = state["iteration"] + 1
            w = cfg.demo_weight_at(k)
            t_it = time.perf_counter()
            ep_returns, ep_success, demo_success = [], [], []

            def on_step(st):
                if not torch.isfinite(st.obs).all() or not torch.isfinite(st.reward).all():
                    raise NonFinite("the env returned a non-finite observation or reward")
                running_ret.add_(st.reward.cpu().double())
                done = (st.terminated | st.truncated).cpu()
                for i in torch.nonzero(done).flatten().tolist():
                    ret, ok = float(running_ret[i]), bool(st.success[i])
                    running_ret[i] = 0.0
                    if st.origin is not None and st.origin[i, 0] >= 0:  # begun from a demo state
                        demo_success.append(ok)
                        if curriculum is not None:
                            curriculum.record(int(st.origin[i, 0]), int(st.origin[i, 1]), ok)
                    else:  # return and success: of the task's own starts, comparable across runs
                        ep_returns.append(ret)
                        ep_success.append(ok)

            try:
                stats = on_policy_iteration(k, w, on_step) if cfg.on_policy else off_policy_iteration(k, w, on_step)
            except NonFinite as e:
                raise NonFinite(f"iteration {k}: {e}; stopped, {ckpts / 'last'} is intact") from None
            if curriculum is not None:
                if curriculum.advance():
                    envs.set_demo_pointers(curriculum.pointers)
                state["curriculum"] = curriculum.state_dict()
            steps = per_env * envs.num_envs
            state["iteration"], state["env_steps"] = k, state["env_steps"] + steps
            state["episodes"] = state.get("episodes", 0) + len(ep_returns) + len(demo_success)
            state["seconds"] = time.perf_counter() - t_base
            row = {"iteration": k, "env_steps": state["env_steps"], "seconds": round(state["seconds"], 2),
                   "episodes": len(ep_returns), "demo_weight": w,
                   "return": sum(ep_returns) / len(ep_returns) if ep_returns else None,
                   "train_success": sum(ep_success) / len(ep_success) if ep_success else None,
                   "demo_episodes": len(demo_success) if starts is not None else None,
                   "demo_start_success": sum(demo_success) / len(demo_success) if demo_success else None,
                   "curriculum_remaining": curriculum.remaining() if curriculum is not None else None,
                   "env_steps_per_s": steps / (time.perf_counter() - t_it), **stats}
            finish(k, row, state, last=state["env_steps"] >= cfg.total_env_steps)
            bar.update(steps)
            bar.set_postfix(it=k, train_success=f"{row['train_success'] or 0:.0%}",
                            best=f"{(state['best'] or {}).get('success_rate', 0):.0%}")
        bar.close()
        metrics_file.close()
        tb.close()
        return {**row, "best": state["best"], "iteration": state["iteration"], "env_steps": state["env_steps"]}
    finally:
        torch.set_num_threads(threads)
        if envs is not None:
            envs.close()
        if eval_envs is not None:
            eval_envs.close()
