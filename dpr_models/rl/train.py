"""`dpr-train rl` (alias `dpr-train dapg`): a state expert from demos. The demos are replayed to states, a BC warm
start fits the policy to them (iteration 0), then each iteration is one rollout and update of the --algo's learner
(DAPG, PPO, RLPD, SAC), evaluated on held-out seeds when due and checkpointed; run.py keeps the run folder.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
from safetensors import SafetensorError
from tqdm import tqdm

from ..checkpoint import keep_dataset_metadata
from ..devices import resolve_device, torch_threads
from .config import KIND, RLConfig
from .curriculum import ReverseCurriculum
from .dapg import DAPG
from .demos import DemoTransitions, check_demos, replay_demos
from .envs import ROBOT, DemoStarts, make_envs
from .evaluate import Evaluator, eval_seeds
from .learner import Learner, bc_warm_start
from .networks import NonFinite
from .ppo import PPO
from .rlpd import RLPD
from .run import RunFolder
from .sac import SAC

log = logging.getLogger(__name__)
LEARNERS: dict[str, type[Learner]] = {"dapg": DAPG, "ppo": PPO, "rlpd": RLPD, "sac": SAC}
METRICS = ("iteration", "env_steps", "seconds", "episodes", "return", "train_success", "success_rate", "demo_weight",
           "demo_episodes", "demo_start_success", "curriculum_remaining",
           "bc_loss", "pg_loss", "value_loss", "demo_loss", "entropy", "approx_kl", "critic_loss", "actor_loss", "alpha",
           "env_steps_per_s")


def train(cfg: RLConfig) -> dict:
    """Run (or resume) training; returns the last metrics row (with `best`)."""
    device = resolve_device(cfg.device)
    if cfg.sim_backend == "physx_cuda" and device.type != "cuda":
        raise ValueError("--sim-backend physx_cuda trains on the GPU: pass --device cuda (or auto on a CUDA machine)")
    run = RunFolder(cfg.out, METRICS)
    control_mode = check_demos(Path(cfg.demos), cfg.task, cfg.control_mode)
    state = run.resume_state(cfg, control_mode)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    if state is None:  # the options first (completed once the envs are up): a start that fails after it resumes
        run.write_config({**cfg.run_json(), "control_mode": control_mode, "kind": KIND})
    keep_dataset_metadata(Path(cfg.demos), run.dataset)
    demos = _demos(cfg, run.demo_file, control_mode)
    starts = _demo_starts(cfg, demos, run.demo_file)
    curriculum = None
    if starts is not None and starts.reverse:
        curriculum = ReverseCurriculum(starts.lengths, cfg.reverse_step, cfg.reverse_threshold, cfg.reverse_window)
    envs = evaluator = None
    # on physx_cpu the learner takes one core, the env processes the others
    with torch_threads(1 if cfg.sim_backend == "physx_cpu" else None):
        try:
            envs = make_envs(cfg.task, control_mode, cfg.max_episode_steps, cfg.envs, cfg.sim_backend, device,
                             starts=starts)
            if envs.obs_dim != demos.obs.shape[1] or envs.act_dim != demos.actions.shape[1]:
                raise ValueError(f"{cfg.demos}: demo states/actions are {demos.obs.shape[1]}/{demos.actions.shape[1]}-D, "
                                 f"the env's {envs.obs_dim}/{envs.act_dim}-D")
            config = {**cfg.run_json(), "control_mode": control_mode, "robot": ROBOT, "obs_dim": envs.obs_dim,
                      "act_dim": envs.act_dim, "squash": not cfg.on_policy, "activation": cfg.activation,
                      "demo_trajectories": demos.trajectories, "demo_transitions": len(demos), "kind": KIND}
            run.write_config(config)
            learner = LEARNERS[cfg.algo](cfg, envs.obs_dim, envs.act_dim, device, demos)
            if state is not None:
                run.restore(learner, state, gen)
                if curriculum is not None and "curriculum" in state:
                    try:
                        curriculum.load_state_dict(state["curriculum"])
                    except (KeyError, TypeError, ValueError) as e:
                        raise ValueError(f"{(run.ckpts / 'last').resolve() / 'state.json'}: {e}") from None
            else:
                run.drop_transitions()
            evaluator = Evaluator(cfg, control_mode, eval_seeds(run.dataset, cfg.eval_episodes), device)
            run.open_metrics(state)
            return _iterate(cfg, state, learner, demos, envs, evaluator, curriculum, run, config, gen, device)
        finally:
            run.close()
            if envs is not None:
                envs.close()
            if evaluator is not None:
                evaluator.close()


def _demos(cfg: RLConfig, demo_file: Path, control_mode: str) -> DemoTransitions:
    """The run's replayed demos: its cache, or the demos' train split replayed (and cached)."""
    if demo_file.exists():
        try:
            return DemoTransitions.load(demo_file, cfg.demo_until)
        except (OSError, SafetensorError, KeyError, ValueError) as e:
            raise ValueError(f"{demo_file}: unreadable ({e}); delete it to replay the demos again") from None
    demos = replay_demos(Path(cfg.demos), cfg.task, control_mode, cfg.progress, cfg.demo_until,
                         workers=cfg.workers if cfg.sim_backend == "physx_cpu" else 1)
    demos.save(demo_file)
    return demos


def _demo_starts(cfg: RLConfig, demos: DemoTransitions, demo_file: Path) -> DemoStarts | None:
    """Where --demo-resets start episodes (None: off)."""
    if cfg.demo_resets == 0:
        return None
    if demos.states is None:
        raise ValueError(f"{demo_file}: holds no simulator states (replayed before --demo-resets existed); start a "
                         "new run with --demo-resets (it replays the demos' shards)")
    k = cfg.demo_reset_trajectories
    if k > demos.trajectories:
        raise ValueError(f"--demo-reset-trajectories {k}: only {demos.trajectories} of the {demos.replayed} train "
                         f"demos in {cfg.demos} replayed to success")
    idx, first = demos.start_steps(k or demos.trajectories)
    return DemoStarts(demos.states.numpy()[idx], demos.obs.numpy()[idx], first, cfg.demo_resets,
                      reverse=cfg.demo_reset_mode == "reverse", horizon_ratio=cfg.demo_horizon_ratio,
                      horizon_min=cfg.demo_horizon_min)


class Episodes:
    """The episodes that end during an iteration, seen step by step (a learner's on_step): return and success of
    those from the task's own initial states (comparable across runs), and success of those begun from a demo
    state, which the reverse curriculum records."""

    def __init__(self, num_envs: int, curriculum: ReverseCurriculum | None):
        self.running = torch.zeros(num_envs, dtype=torch.float64)  # returns of the episodes in progress
        self.curriculum = curriculum
        self.returns: list[float] = []
        self.success: list[bool] = []
        self.demo_success: list[bool] = []

    def new_iteration(self) -> None:
        self.returns, self.success, self.demo_success = [], [], []

    def __call__(self, st) -> None:
        if not torch.isfinite(st.obs).all() or not torch.isfinite(st.reward).all():
            raise NonFinite("the env returned a non-finite observation or reward")
        self.running.add_(st.reward.cpu().double())
        done = (st.terminated | st.truncated).cpu()
        for i in torch.nonzero(done).flatten().tolist():
            ret, ok = float(self.running[i]), bool(st.success[i])
            self.running[i] = 0.0
            if st.origin is not None and st.origin[i, 0] >= 0:  # begun from a demo state
                self.demo_success.append(ok)
                if self.curriculum is not None:
                    self.curriculum.record(int(st.origin[i, 0]), int(st.origin[i, 1]), ok)
            else:
                self.returns.append(ret)
                self.success.append(ok)

    def row(self, demo_starts: bool) -> dict:
        """This iteration's columns of metrics.csv (`demo_starts`: the run has demo resets)."""
        mean = lambda xs: sum(xs) / len(xs) if xs else None  # noqa: E731
        return {"episodes": len(self.returns), "return": mean(self.returns), "train_success": mean(self.success),
                "demo_episodes": len(self.demo_success) if demo_starts else None,
                "demo_start_success": mean(self.demo_success)}


def _finish(k: int, row: dict, state: dict, last: bool, cfg: RLConfig, learner: Learner, evaluate: Evaluator,
            run: RunFolder, config: dict, gen: torch.Generator) -> dict:
    """The end of iteration k: evaluated (if due), checkpointed, logged; `last` moves to k only when all of it is
    written. `state["best"]` follows a better evaluation."""
    if not learner.finite():
        raise NonFinite(f"iteration {k}: a network weight became non-finite; stopped, {run.ckpts / 'last'} is intact")
    best = None
    if cfg.evaluates(k, last):
        res = evaluate(learner.policy, k)
        run.write_eval(k, res)
        row["success_rate"] = res["success_rate"]
        if state["best"] is None or res["success_rate"] > state["best"]["success_rate"]:
            state["best"] = {"iteration": k, "checkpoint": f"{k:06d}", "success_rate": res["success_rate"],
                             "env_steps": state["env_steps"]}
            best = res
    run.commit(k, row, learner, config, state, gen, best, cfg.keep_checkpoints)
    return row


def _iterate(cfg: RLConfig, state: dict | None, learner: Learner, demos: DemoTransitions, envs,
             evaluate: Evaluator, curriculum: ReverseCurriculum | None, run: RunFolder, config: dict,
             gen: torch.Generator, device: torch.device) -> dict:
    """Iteration 0 (the warm start) of a new run, then iterations until --total-env-steps; the last row."""
    finish = dict(cfg=cfg, learner=learner, evaluate=evaluate, run=run, config=config, gen=gen)
    t_start = time.perf_counter()
    if state is None:  # iteration 0: the BC warm start alone (the cheapest end-to-end check)
        if cfg.warm_start or not cfg.online_norm:
            learner.policy.norm.update(demos.obs.to(device))  # the statistics the warm start is fitted under
        bc = bc_warm_start(learner.policy, demos, cfg, device, gen) if cfg.warm_start else None
        state = {"iteration": 0, "env_steps": 0, "seconds": time.perf_counter() - t_start, "best": None, "updates": 0,
                 "episodes": 0}
        row = _finish(0, {"iteration": 0, "env_steps": 0, "seconds": state["seconds"], "bc_loss": bc,
                          "demo_weight": cfg.demo_weight_at(0)}, state, last=False, **finish)
        log.info("bc warm start: %s", row)
    t_base = time.perf_counter() - state["seconds"]
    if curriculum is not None:
        envs.set_demo_pointers(curriculum.pointers)
    obs = envs.reset([int(torch.randint(2**31 - 1, (1,), generator=gen)) + i for i in range(envs.num_envs)])
    per_env = max(1, cfg.steps_per_iteration // envs.num_envs)
    bar = tqdm(total=cfg.total_env_steps, initial=min(state["env_steps"], cfg.total_env_steps), unit="step",
               desc=f"{cfg.algo} {cfg.task}", disable=not cfg.progress, dynamic_ncols=True)
    episodes = Episodes(envs.num_envs, curriculum)
    row: dict = {}
    while state["env_steps"] < cfg.total_env_steps:
        k = state["iteration"] + 1
        t_it = time.perf_counter()
        episodes.new_iteration()
        try:
            it = learner.iterate(envs, obs, per_env, k, gen, episodes)
        except NonFinite as e:
            raise NonFinite(f"iteration {k}: {e}; stopped, {run.ckpts / 'last'} is intact") from None
        obs = it.obs
        if it.transitions is not None:
            run.save_transitions(k, it.transitions)
        state["updates"] = learner.updates
        if curriculum is not None:
            if curriculum.advance():
                envs.set_demo_pointers(curriculum.pointers)
            state["curriculum"] = curriculum.state_dict()
        steps = per_env * envs.num_envs
        state["iteration"], state["env_steps"] = k, state["env_steps"] + steps
        state["episodes"] = state.get("episodes", 0) + len(episodes.returns) + len(episodes.demo_success)
        state["seconds"] = time.perf_counter() - t_base
        row = {"iteration": k, "env_steps": state["env_steps"], "seconds": round(state["seconds"], 2),
               "demo_weight": cfg.demo_weight_at(k), **episodes.row(demo_starts=cfg.demo_resets > 0),
               "curriculum_remaining": curriculum.remaining() if curriculum is not None else None,
               "env_steps_per_s": steps / (time.perf_counter() - t_it), **it.stats}
        _finish(k, row, state, last=state["env_steps"] >= cfg.total_env_steps, **finish)
        bar.update(steps)
        bar.set_postfix(it=k, train_success=f"{row['train_success'] or 0:.0%}",
                        best=f"{(state['best'] or {}).get('success_rate', 0):.0%}")
    bar.close()
    return {**row, "best": state["best"], "iteration": state["iteration"], "env_steps": state["env_steps"]}
