"""The options of `dpr-train rl` (`dpr-train dapg`: its earlier name) as a frozen dataclass the CLI is generated
from, and what a `--resume` may change: runs made before an option existed resume with what they did (LEGACY)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

KIND = "dpr-rl-expert"  # config.json's kind: what eval, collect-demos and --resume recognise
ALGOS = ("dapg", "ppo", "rlpd", "sac")
ON_POLICY = ("dapg", "ppo")  # PPO's learner; dapg adds the demo term
# Options that may change on --resume (how long, how often, how visible); everything else must match.
RESUMABLE = ("total_env_steps", "eval_every", "eval_episodes", "eval_workers", "progress", "resume", "keep_checkpoints")
# Where and how a run ran, not what it computes: left out of the config.json a run writes (the run folder may move;
# --progress and --resume say how this one command runs) and of a shipped expert's (pipelines/recipes/ship_expert.py)
MACHINE = ("out", "progress", "resume")


def resolve_activation(policy_activation: str, algo: str) -> str:
    """`auto`: tanh for the on-policy algorithms (PPO's network), relu for the off-policy ones (RLPD's)."""
    if policy_activation != "auto":
        return policy_activation
    return "tanh" if algo in ON_POLICY else "relu"


def resolve_policy_lr(policy_lr: float, lr: float) -> float:
    """0: the policy learns at --lr."""
    return policy_lr or lr


@dataclass(frozen=True)
class RLConfig:
    """Train a state-based expert with demo-augmented RL on ManiSkill (DAPG, PPO, RLPD or SAC), from demos."""

    task: str
    """ManiSkill 3 task id (PickCube-v1, StackCube-v1, ...); the demos must be of this task."""
    demos: Path
    """A demos task folder (OUT/<task> of collect-demos or convert-demos): its train split's trajectories are
    replayed from their seeds in a state env to get (state, action, reward) transitions."""
    out: Path
    """Run folder: config.json, metrics.csv, tb/, evals/, demos.safetensors, checkpoints/{last,best}."""
    algo: Literal["dapg", "ppo", "rlpd", "sac"] = "dapg"
    """dapg: PPO with DAPG's decaying demo log-likelihood term (ManiSkill2-Learn's form) after a BC warm start;
    ppo: PPO alone, from scratch; rlpd: SAC with demos mixed into every batch (RLPD) plus the decaying demo term,
    after a BC warm start; sac: SAC alone, from scratch."""
    control_mode: str = ""
    """The action space the expert acts in; must be the demos' ('' : the demos' control mode)."""
    max_episode_steps: int = 50
    """Training and evaluation horizon (PickCube/StackCube: ManiSkill's default 50)."""
    total_env_steps: int = 2_000_000
    """Stop after this many environment steps (may be raised on --resume)."""
    steps_per_iteration: int = 4000
    """Env steps per iteration (all envs together): one PPO batch, or one SAC stretch between checkpoints."""
    workers: int = 2
    """CPU env processes (ManiSkill on the CPU runs one env per process)."""
    num_envs: int = 1
    """Envs per process: 1 on physx_cpu; a batch of GPU envs on physx_cuda (e.g. 1024)."""
    sim_backend: Literal["physx_cpu", "physx_cuda"] = "physx_cpu"
    """physx_cpu: `workers` processes of one env; physx_cuda: one batch of num_envs envs on the GPU."""
    device: str = "auto"
    """Where the networks train: cuda, cpu, or auto."""
    gamma: float = 0.8
    """Discount (ManiSkill's PickCube baselines: 0.8 with 50-step episodes)."""
    hidden: int = 256
    """Width of the three hidden layers of every network."""
    lr: float = 3e-4
    """Adam learning rate of every network."""
    policy_lr: float = 0.0
    """Adam learning rate of the policy alone (0: --lr): a lower one fine-tunes a warm-started policy gently."""
    policy_activation: Literal["auto", "tanh", "relu"] = "auto"
    """The policy MLP's activation: auto is Tanh for PPO's policy (mjrl's gaussian_mlp) and ReLU for SAC's; relu
    gives PPO's policy the layers that fit StackCube's demos more closely in the warm start."""
    # -- warm start and the demo term ---------------------------------------------------------------------
    bc_epochs: int = 200
    """Behaviour-cloning passes over the demos' transitions before any RL (dapg, rlpd; 0: no warm start)."""
    bc_batch_size: int = 256
    """Demo transitions per warm-start batch."""
    demo_weight: float = 0.1
    """lambda0: weight of the demo term at iteration 0 (dapg: the demos' negative log-likelihood under the
    policy; rlpd: the squared error of its action to the demos')."""
    demo_decay: float = 0.95
    """lambda1: the demo term is weighted lambda0 * lambda1^k at iteration k."""
    demo_until: Literal["success", "end"] = "success"
    """How much of each demo the runs learn from: up to its first success, or to its end (the expert's steps after
    it too: ManiSkill's StackCube planner opens the gripper over 6 steps, and its first already succeeds, so up to
    success each demo shows the release once)."""
    demo_resets: float = 0.0
    """Share of training episodes that start from a demo state (a step of a replayed demo, as --demo-reset-mode
    says: its simulator state and observation) instead of the task's initial distribution: demo resets, as in Nair et al.
    2018, for tasks whose later stages the policy rarely reaches (dapg, rlpd; physx_cpu). Evaluation always starts
    from the task's own initial states. 0: off."""
    demo_reset_mode: Literal["uniform", "reverse"] = "uniform"
    """Which demo state a demo-started episode begins from: uniform (any step of any demo), or reverse (RFCL's
    reverse curriculum: each demo's start begins at its last step and moves --reverse-step steps back once
    episodes started there succeed in --reverse-threshold of the last --reverse-window)."""
    demo_reset_trajectories: int = 0
    """Demo resets start only from the first K of the train demos (in the dataset's order), while warm start and
    the demo term use all of them: RFCL learns from a handful of demos, so each demo's start gets many episodes
    and its curriculum moves quickly (reverse: 80 demos of about 100 steps took 4+ iterations per 5-step move on
    StackCube). 0: all."""
    demo_horizon_ratio: float = 3.0
    """A demo-started episode is cut after max(--demo-horizon-min, this x the steps its demo took from that state)
    rather than the task's horizon (RFCL's dynamic time limits: an episode one step from success does not run 200
    steps); 0: the task's horizon."""
    demo_horizon_min: int = 40
    """The shortest time limit of a demo-started episode (with --demo-horizon-ratio)."""
    reverse_step: int = 5
    """Steps a demo's start moves back once mastered (reverse)."""
    reverse_threshold: float = 0.75
    """Success share over the last --reverse-window episodes from a demo's start that moves it back (reverse)."""
    reverse_window: int = 4
    """Episodes from a demo's current start that decide whether it moves back (reverse)."""
    obs_norm: Literal["auto", "online", "demos"] = "auto"
    """Observation normaliser: online (running statistics of every rollout), demos (the demo states' statistics,
    then frozen: a warm-started off-policy actor keeps the inputs it was fitted on), auto (demos for rlpd, online
    otherwise: PPO refits every iteration)."""
    # -- PPO (dapg, ppo) ----------------------------------------------------------------------------------
    gae_lambda: float = 0.9
    """GAE lambda."""
    clip: float = 0.2
    """PPO ratio clip."""
    update_epochs: int = 8
    """Passes over each PPO batch."""
    minibatch_size: int = 800
    """Samples per PPO minibatch."""
    ent_coef: float = 0.0
    """Entropy bonus."""
    vf_coef: float = 0.5
    """Value-loss weight."""
    target_kl: float = 0.1
    """Stop an iteration's epochs once the approximate KL passes this (0: never)."""
    init_log_std: float = -2.0
    """Log standard deviation of the policy's exploration noise at the start (after the warm start too); keep it
    near the spread of the demos' actions, or the noise drowns a warm-started policy."""
    value_warmup: int = 0
    """PPO iterations (dapg, ppo) in which only the value function learns: the warm-started policy collects their
    rollouts unchanged while the value fits their returns, so the first policy updates weigh actions by a trained
    baseline rather than an untrained one (as --critic-warmup does for rlpd). 0: off."""
    # -- SAC (rlpd, sac) ----------------------------------------------------------------------------------
    batch_size: int = 256
    """Transitions per SAC update (rlpd: half from the demos, half online, as in RLPD)."""
    updates_per_step: float = 0.5
    """Gradient updates per env step (the update-to-data ratio)."""
    buffer_size: int = 1_000_000
    """Online replay capacity (transitions)."""
    learning_starts: int = 2000
    """Env steps before the first SAC update."""
    critic_warmup: int = 2000
    """SAC updates of the critics alone before the actor moves (keeps the warm-started policy while Q learns)."""
    tau: float = 0.01
    """Target-network Polyak rate."""
    init_alpha: float = 0.05
    """Initial entropy temperature (tuned automatically towards entropy -action_dim)."""
    # -- evaluation, checkpoints --------------------------------------------------------------------------
    eval_every: int = 5
    """Iterations between evaluations on held-out seeds (the first and last are always evaluated; 0: never)."""
    eval_episodes: int = 50
    """Episodes per evaluation, from seeds disjoint from the demos' (the demos' eval_seeds)."""
    eval_workers: int = 1
    """Env processes for evaluation."""
    keep_checkpoints: int = 1
    """Iteration checkpoints kept besides last and best."""
    seed: int = 0
    """Seeds the networks, the episodes and the sampling."""
    resume: bool = False
    """Continue from OUT/checkpoints/last (a kill loses at most the iteration in progress)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        for name in ("max_episode_steps", "total_env_steps", "steps_per_iteration", "workers", "num_envs", "hidden",
                     "update_epochs", "minibatch_size", "batch_size", "buffer_size", "eval_episodes", "eval_workers",
                     "bc_batch_size", "reverse_step", "reverse_window"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.minibatch_size < 2 or self.batch_size < 2:
            raise ValueError(f"--minibatch-size and --batch-size must be >= 2 (advantages are standardised per "
                             f"minibatch), got {self.minibatch_size} and {self.batch_size}")
        for name in ("bc_epochs", "learning_starts", "critic_warmup", "eval_every", "keep_checkpoints", "demo_weight",
                     "ent_coef", "target_kl", "updates_per_step", "demo_horizon_ratio", "demo_horizon_min",
                     "demo_reset_trajectories", "value_warmup", "policy_lr"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {getattr(self, name)}")
        for name in ("gamma", "gae_lambda", "demo_decay", "tau", "reverse_threshold"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must be in (0, 1], got {getattr(self, name)}")
        if not self.lr > 0 or not self.clip > 0:
            raise ValueError(f"--lr and --clip must be > 0, got {self.lr} and {self.clip}")
        if not 0.0 <= self.demo_resets <= 1.0:
            raise ValueError(f"--demo-resets is a share of episodes, in [0, 1], got {self.demo_resets}")
        if self.demo_resets > 0 and self.algo in ("ppo", "sac"):
            raise ValueError(f"--demo-resets starts episodes from demo states: --algo {self.algo} learns from scratch "
                             "(use dapg or rlpd)")
        if self.demo_reset_mode == "reverse" and self.demo_resets == 0:
            raise ValueError("--demo-reset-mode reverse needs --demo-resets > 0 (the share of episodes it starts)")
        if self.demo_reset_trajectories and self.demo_resets == 0:
            raise ValueError("--demo-reset-trajectories needs --demo-resets > 0 (the share of episodes it starts)")
        if self.value_warmup and not self.on_policy:
            raise ValueError(f"--value-warmup is for PPO's value function (dapg, ppo); --algo {self.algo} has "
                             "--critic-warmup")
        if self.demo_resets > 0 and self.sim_backend == "physx_cuda":
            raise ValueError("--demo-resets runs on physx_cpu envs for now (not yet written for batched GPU envs)")
        if self.sim_backend == "physx_cpu" and self.num_envs != 1:
            raise ValueError(f"--num-envs {self.num_envs}: ManiSkill runs one env per process on physx_cpu; use "
                             "--workers N for N env processes (or --sim-backend physx_cuda for batched GPU envs)")

    @property
    def on_policy(self) -> bool:
        return self.algo in ON_POLICY

    @property
    def envs(self) -> int:
        """Envs stepping together."""
        return self.num_envs if self.sim_backend == "physx_cuda" else self.workers

    @property
    def warm_start(self) -> bool:
        """BC on the demos before RL: dapg and rlpd; ppo and sac start from scratch."""
        return self.bc_epochs > 0 and self.algo in ("dapg", "rlpd")

    @property
    def activation(self) -> str:
        """The policy's activation, resolved: tanh or relu."""
        return resolve_activation(self.policy_activation, self.algo)

    @property
    def actor_lr(self) -> float:
        """The policy's learning rate, resolved."""
        return resolve_policy_lr(self.policy_lr, self.lr)

    @property
    def online_norm(self) -> bool:
        return self.obs_norm == "online" or (self.obs_norm == "auto" and self.algo != "rlpd")

    def policy_frozen(self, iteration: int) -> bool:
        """Iteration k is a value warm-up: the value function alone learns."""
        return 1 <= iteration <= self.value_warmup

    def demo_weight_at(self, iteration: int) -> float:
        """lambda0 * lambda1^k; 0 for the from-scratch variants (ppo, sac) and in a value warm-up."""
        if self.algo in ("ppo", "sac") or self.policy_frozen(iteration):
            return 0.0
        return self.demo_weight * self.demo_decay ** iteration

    def evaluates(self, iteration: int, last: bool) -> bool:
        return self.eval_every > 0 and (iteration == 0 or last or iteration % self.eval_every == 0)

    def to_json(self) -> dict:
        """Every option, paths as places (what --resume compares)."""
        from dpr_data.loaders import location

        return {k: location(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}

    def run_json(self) -> dict:
        """The options as the run's config.json records them: to_json without MACHINE."""
        return {k: v for k, v in self.to_json().items() if k not in MACHINE}


# What a run made before an option existed did, as that option's value: such a run resumes only with it.
LEGACY = {"demo_resets": 0.0, "demo_reset_mode": "uniform", "demo_horizon_ratio": 0.0, "demo_horizon_min": 0,
          "demo_reset_trajectories": 0, "demo_until": "success", "policy_activation": "auto", "value_warmup": 0, "policy_lr": 0.0}
RESOLVED = ("policy_activation", "policy_lr")  # compared as they resolve (comparable)
REPLAY_OPTIONS = ("task", "demos", "control_mode", "demo_until")  # what shapes RUN/demos.safetensors
DEMO_RESET_OPTIONS = ("demo_reset_mode", "demo_horizon_ratio", "demo_horizon_min", "reverse_step", "reverse_threshold",
                      "reverse_window", "demo_reset_trajectories")


def comparable(cfg: dict) -> dict:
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


def check_resume(saved: dict, now: dict, where: Path, only: tuple[str, ...] | None = None) -> None:
    """ValueError naming the options of `now` (a config's to_json) that differ from the run's `saved` config.json
    where they must match on --resume (the run folder itself may have moved: `out` is not compared); `only`: just
    these."""
    from ..checkpoint import resume_mismatch

    raw = {k: ({**LEGACY, **saved}.get(k), {**LEGACY, **now}.get(k)) for k in RESOLVED}
    saved, now = comparable(saved), comparable(now)
    if only is not None:
        saved = {k: v for k, v in saved.items() if k in only}
    # an option given alike that resolves apart follows another (--algo, --lr), which is named itself
    resumable = (*RESUMABLE, *(k for k, (a, b) in raw.items() if a == b))
    changed = resume_mismatch(saved, now, resumable, paths=("demos",))
    if changed:
        raise ValueError(f"{where}: --resume with changed options ({'; '.join(changed)}); rerun with the run's options "
                         "or choose another --out")
