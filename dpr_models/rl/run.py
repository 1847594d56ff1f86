"""The run folder of `dpr-train rl`: the resume guard, config.json, metrics.csv and TensorBoard, the evaluations'
files, the checkpoints (save, `last` / `best` links, pruning, restore) and the online transitions of the
off-policy learners. train.py says what and when; it writes the replayed demos (demos.safetensors) and the
demos' metadata (dataset/) itself.

    RUN/config.json          the resolved config (+ obs_dim, act_dim, control_mode, robot, demo counts; without
                             config.MACHINE: where the run folder was, how the command showed its progress)
    RUN/metrics.csv, tb/     one row per iteration (train.METRICS); iteration 0 is the BC warm start alone
    RUN/evals/iter-NNNNNN.json  each evaluation; RUN/eval.json the best
    RUN/demos.safetensors    the replayed demo transitions (a resume never replays again)
    RUN/buffer/NNNNNN.safetensors  (rlpd, sac) each iteration's online transitions: the replay survives a resume
    RUN/checkpoints/NNNNNN/  policy.safetensors (policy + observation normaliser: what the expert loads),
                             config.json, training.safetensors, rng.safetensors, state.json; `last` and `best`
                             are symlinks; `last` moves only once an iteration is whole
    RUN/dataset/             the demos' manifest, stats and index (held-out seeds; the run outlives the shards)
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dpr_data.shards.manifest import write_json_atomic

from .. import runs
from ..checkpoint import cpu_tensors, link, prune_checkpoints, refuse_other_run, write_checkpoint
from .config import KIND, REPLAY_OPTIONS, RLConfig, check_resume
from .learner import Learner


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_tensors(path: Path, hint: str = "") -> dict[str, torch.Tensor]:
    """A safetensors file, or ValueError naming it (and `hint`: what to do about it)."""
    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise ValueError(f"{path}: unreadable ({e}){hint}") from None


class RunFolder(runs.RunFolder):
    """RUN (the module doc): the run folder every trainer keeps (dpr_models.runs: config.json, metrics.csv, tb/),
    with what an RL run adds. Made for a run: refuses a folder that holds another kind of run."""

    def __init__(self, out: Path, columns: Sequence[str]):
        """`columns`: metrics.csv's, in order."""
        super().__init__(out, "rl", tuple(columns), "rl")
        self.demo_file = self.out / "demos.safetensors"
        self.buffer = self.out / "buffer"
        self.dataset = self.out / "dataset"
        refuse_other_run(self.out, "rl")

    # -- the resume guard ---------------------------------------------------------------------------------------
    def resume_state(self, cfg: RLConfig, control_mode: str) -> dict | None:
        """The state.json of checkpoints/last to go on from with --resume (None: start, or start again in place a run
        killed before its first checkpoint); ValueError where the options differ from the run's or there is
        nothing to resume, or without --resume where the folder is not empty."""
        out, ckpts = self.out, self.ckpts
        if not cfg.resume:
            if out.exists() and any(out.iterdir()):
                raise ValueError(f"{out}: not empty; pass --resume to continue a run or choose another --out")
            return None
        now = {**cfg.to_json(), "control_mode": control_mode}
        if (ckpts / "last").exists():
            saved = read_json(ckpts / "last" / "config.json")
            if saved is None or saved.get("kind") != KIND:
                raise ValueError(f"{out}: not a dpr-train rl run (its checkpoints/last has no rl config)")
            check_resume(saved, now, out)
            state = read_json(ckpts / "last" / "state.json")
            if state is None:
                raise ValueError(f"{ckpts / 'last' / 'state.json'}: missing or unreadable")
            return state
        prior = read_json(out / "config.json")
        if prior is not None and prior.get("kind") == KIND:
            # stopped before its first checkpoint: it starts again in place, with the replayed demos it has (their
            # options must match; the others may change, as nothing was trained)
            check_resume(prior, now, out, only=REPLAY_OPTIONS)
            return None
        raise ValueError(f"{ckpts / 'last'}: no checkpoint to resume from")

    # -- checkpoints ----------------------------------------------------------------------------------------------
    def save_checkpoint(self, name: str, learner: Learner, config: dict, state: dict, gen: torch.Generator) -> Path:
        return write_checkpoint(self.ckpts / name, {
            "policy.safetensors": cpu_tensors(learner.policy.state_dict()),
            "training.safetensors": learner.training_tensors(),
            "rng.safetensors": {"torch": torch.get_rng_state(), "sampler": gen.get_state()}}, config, state)

    def restore(self, learner: Learner, state: dict, gen: torch.Generator) -> None:
        """checkpoints/last into `learner` (its policy, training state, replay) and the random generators; `best`
        and eval.json as `state` says (a kill between `last` and `best` moving left them behind)."""
        last = (self.ckpts / "last").resolve()
        learner.policy.load_state_dict(load_tensors(last / "policy.safetensors"))
        learner.load_training(load_tensors(last / "training.safetensors"), state.get("updates", 0))
        rng = load_tensors(last / "rng.safetensors")
        torch.set_rng_state(rng["torch"])
        gen.set_state(rng["sampler"])
        if learner.replay is not None:
            for chunk in self.transitions(state["iteration"]):
                learner.replay.add(**chunk)
        best = state.get("best")
        if best is not None:
            link(self.ckpts, "best", best["checkpoint"])
            ev = self.out / "evals" / f"iter-{best['iteration']:06d}.json"
            if ev.exists():
                shutil.copyfile(ev, self.out / "eval.json")

    # -- the off-policy learners' online transitions --------------------------------------------------------------
    def save_transitions(self, iteration: int, transitions: dict[str, torch.Tensor]) -> None:
        """An iteration's transitions (atomic), for a resume to refill the replay with."""
        self.buffer.mkdir(exist_ok=True)
        tmp = self.buffer / f".{iteration:06d}.tmp"
        save_file({f: v.contiguous() for f, v in transitions.items()}, str(tmp))
        os.replace(tmp, self.buffer / f"{iteration:06d}.safetensors")

    def transitions(self, upto: int) -> Iterator[dict[str, torch.Tensor]]:
        """The saved transitions of iterations 1..upto, in order; later ones (a killed iteration's) are deleted."""
        if not self.buffer.is_dir():
            return
        for f in sorted(self.buffer.glob("*.safetensors")):
            if int(f.stem) > upto:
                f.unlink()  # the killed iteration's transitions: redone
            else:
                yield load_tensors(f, "; delete it and the checkpoints after it, or start a new run")

    def drop_transitions(self) -> None:
        """A start over in place: no stale transitions."""
        shutil.rmtree(self.buffer, ignore_errors=True)

    # -- metrics, evaluations, the end of an iteration ------------------------------------------------------------
    def open_metrics(self, state: dict | None) -> None:
        """metrics.csv cut to the rows of the iterations `state` has (none: a new run), to append to; TensorBoard."""
        self.open_log(None if state is None else (lambda r: int(r["iteration"]) <= state["iteration"]))

    def write_eval(self, iteration: int, res: dict) -> None:
        (self.out / "evals").mkdir(exist_ok=True)
        write_json_atomic(self.out / "evals" / f"iter-{iteration:06d}.json", res)

    def commit(self, iteration: int, row: dict, learner: Learner, config: dict, state: dict, gen: torch.Generator,
               best: dict | None, keep: int) -> None:
        """An iteration's end: its checkpoint, its metrics row, then `last` moved to it (and `best` with eval.json,
        where `best` is its new best evaluation); the unlinked checkpoints beyond the `keep` newest pruned."""
        name = f"{iteration:06d}"
        self.save_checkpoint(name, learner, {**config, "iteration": iteration}, state, gen)
        self.log(row, state["env_steps"], "iteration")  # TensorBoard's x: env steps
        link(self.ckpts, "last", name)
        if best is not None:  # a new best, once the iteration is whole (a resume re-links it from the state)
            link(self.ckpts, "best", name)
            write_json_atomic(self.out / "eval.json", best)
        prune_checkpoints(self.ckpts, keep, linked=("last", "best"))
