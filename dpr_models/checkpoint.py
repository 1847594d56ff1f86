"""Checkpoints as directories of safetensors + JSON: nothing pickled, exact resume.

    <dir>/config.json          the run's resolved config
    <dir>/model.safetensors    every parameter and buffer (online and momentum branches)
    <dir>/encoder.safetensors  the online encoder alone (what BC finetuning loads), in torchvision resnet18's
                               key layout (torchvision, timm and others load it with strict=False: no fc)
    <dir>/optimizer.safetensors  the optimizer's tensors, by parameter index
    <dir>/rng.safetensors      torch's CPU (and CUDA) generator states
    <dir>/state.json           step, epoch, the loader's state, anything else the trainer keeps
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from dpr_data import faults


def resume_mismatch(saved: dict, now: dict, resumable: tuple[str, ...] = (), paths: tuple[str, ...] = ()) -> list[str]:
    """The options of `now` that differ from a run's saved config.json, as `--flag NOW (the run has SAVED)`:
    those outside `resumable` (what a resume may change) and `out` (a run folder may move). Options in `paths` are
    compared as places (dpr_data.loaders.location): the same folder spelt relatively, from another working
    directory or as a file:// URL is the same; another folder is not."""
    from dpr_data.loaders import location

    def norm(k, v):
        return location(v) if k in paths and isinstance(v, str) and v else v

    return [f"--{k.replace('_', '-')} {now[k]} (the run has {saved[k]})" for k in sorted(now)
            if k not in (*resumable, "out") and k in saved and norm(k, saved[k]) != norm(k, now[k])]


def optimizer_tensors(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    """An optimizer's state tensors as `<parameter index>.<name>` (what optimizer.safetensors holds)."""
    params = [p for g in opt.param_groups for p in g["params"]]
    return {f"{i}.{k}": v.detach().contiguous().cpu() for i, p in enumerate(params)
            for k, v in opt.state.get(p, {}).items() if isinstance(v, torch.Tensor)}


def load_optimizer_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    """The inverse of optimizer_tensors: state on each parameter's device, Adam's `step` a float CPU tensor (as
    torch keeps it unless capturable)."""
    params = [p for g in opt.param_groups for p in g["params"]]
    for key, v in tensors.items():
        i, name = key.split(".", 1)
        p = params[int(i)]
        opt.state[p][name] = v.float().cpu() if name == "step" else v.to(p.device)


def run_folder(checkpoint: Path) -> Path:
    """The run (or shipped expert) folder a resolved checkpoint belongs to: RUN for RUN/checkpoints/<name>, else the
    checkpoint folder itself."""
    return checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint


def shown_checkpoint(checkpoint: Path, record: Path | None = None) -> str:
    """A checkpoint as an evaluation records it: RUN/checkpoints/NAME as `checkpoints/NAME` when the record is
    written inside RUN (None: it is, as a training's evaluations are), so it names no machine's folders and stays
    true when the run moves or ships; as given otherwise (a record elsewhere must say which run)."""
    checkpoint = Path(checkpoint)
    run = run_folder(checkpoint)
    inside = record is None or Path(record).absolute().is_relative_to(run.absolute())
    return str(checkpoint.relative_to(run)) if run != checkpoint and inside else str(checkpoint)


RUN_KINDS = {"pretrain": "a dpr-train pretrain run", "bc": "a dpr-train bc run", "rl": "a dpr-train rl run"}


def run_kind(out: Path) -> str | None:
    """What made the run folder `out`, from its config.json (None: no run there, or one this tool did not write)."""
    try:
        cfg = json.loads((Path(out) / "config.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(cfg, dict):
        return None
    if cfg.get("kind") == "dpr-rl-expert":
        return "rl"
    if "spec" in cfg and "policy" in cfg:
        return "bc"
    if "method" in cfg and "data" in cfg:
        return "pretrain"
    return None


def refuse_other_run(out: Path, kind: str) -> None:
    """One line when --out holds a run of another kind (its checkpoints would be resumed or overwritten as this one's)."""
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"{out}: exists and is not a folder; choose another --out")
    other = run_kind(out)
    if other is not None and other != kind:
        raise ValueError(f"{out}: holds {RUN_KINDS[other]}, not {RUN_KINDS[kind]}; choose another --out")


def resolve_run_checkpoint(path: Path, which: str, weights: str, kind: str) -> Path:
    """A checkpoint folder (holding `weights`), or RUN/checkpoints/<which> (best falls back to last); ValueError
    naming what was expected otherwise."""
    path = Path(path)
    if (path / weights).is_file():
        return path
    for name in ((which, "last") if which == "best" else (which,)):
        if (path / "checkpoints" / name / weights).is_file():
            return (path / "checkpoints" / name).resolve()
    raise ValueError(f"{path}: no {kind} checkpoint (expected {path / 'checkpoints' / which / weights} or a "
                     "checkpoint folder)")


def cpu_tensors(d: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state dict as contiguous CPU tensors (what safetensors saves)."""
    return {k: v.detach().contiguous().cpu() for k, v in d.items()}


def link(parent: Path, name: str, target: str) -> None:
    """Point parent/name at parent/target, atomically."""
    tmp_link = parent / f".{name}.tmp"
    tmp_link.unlink(missing_ok=True)
    tmp_link.symlink_to(target)
    os.replace(tmp_link, parent / name)
    if name == "last":
        faults.point("checkpoint")


def write_checkpoint(directory: Path, tensors: dict[str, dict[str, torch.Tensor]], config: dict, state: dict) -> Path:
    """A checkpoint folder written atomically (a temporary folder renamed into place): each of `tensors`
    ({file name: tensors}) as safetensors, config.json and state.json. Every trainer's checkpoints go through here."""
    directory = Path(directory)
    tmp = directory.with_name(f".{directory.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, t in tensors.items():
        save_file(t, str(tmp / name))
    (tmp / "config.json").write_text(json.dumps(config, indent=1, sort_keys=True))
    (tmp / "state.json").write_text(json.dumps(state, indent=1, sort_keys=True))
    shutil.rmtree(directory, ignore_errors=True)
    os.replace(tmp, directory)
    return directory


def save_checkpoint(directory: Path, model: torch.nn.Module, encoder: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    config: dict, state: dict, link_last: bool = True) -> Path:
    """Write atomically (write_checkpoint) and point <parent>/last at it (unless link_last is False: the caller
    links it once everything that belongs to the checkpoint is written)."""
    enc = encoder.torchvision_state_dict() if hasattr(encoder, "torchvision_state_dict") else encoder.state_dict()
    rng = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng.update({f"cuda{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
    directory = write_checkpoint(directory, {
        "model.safetensors": cpu_tensors(model.state_dict()),
        "encoder.safetensors": cpu_tensors(enc),  # torchvision's key layout (encoders.py)
        "optimizer.safetensors": optimizer_tensors(optimizer),
        "rng.safetensors": rng}, config, state)
    if link_last:
        link(directory.parent, "last", directory.name)
    return directory


def prune_checkpoints(ckpts: Path, newest: int | None = 0, linked: tuple[str, ...] = ("last",)) -> None:
    """Delete checkpoint folders under `ckpts` except the `newest` newest (by step name; None keeps all, 0 none) and
    those the links `linked` point at. Hidden (in-progress) folders are left alone."""
    if newest is None:
        return
    keep = {os.readlink(ckpts / n) for n in linked if (ckpts / n).is_symlink()}
    steps = sorted((d for d in ckpts.iterdir() if d.is_dir() and not d.is_symlink() and not d.name.startswith(".")),
                   key=lambda d: (len(d.name), d.name))  # step numbers past their zero padding still sort last
    if newest > 0:
        keep |= {d.name for d in steps[-newest:]}  # all of them while there are fewer than `newest`
    for d in steps:
        if d.name not in keep:
            shutil.rmtree(d)


def saved_config(directory: Path) -> dict:
    """A checkpoint's config.json (the run's options as saved with it); a missing or damaged one is one line."""
    path = Path(directory) / "config.json"
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: damaged checkpoint ({e}); resume from an earlier checkpoint (point "
                         f"{Path(directory).parent / 'last'} at it) or start a new --out") from None
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: damaged checkpoint (not a json object of options)")
    return cfg


def load_checkpoint(directory: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None,
                    needs: tuple[str, ...] = ("step",)) -> dict:
    """Restore model, optimizer and RNG in place; returns state.json (a dict holding `needs`, integer step and
    epoch). Every file is read and checked before anything is restored: a truncated, missing or mismatched one is
    one ValueError line naming it."""
    directory = Path(directory).resolve()
    hint = f"resume from an earlier checkpoint (point {directory.parent / 'last'} at it) or start a new --out"

    def bad(name: str, why) -> ValueError:
        return ValueError(f"{directory / name}: damaged checkpoint ({why}); {hint}")

    files = {}
    for name in ("model", "rng") + (("optimizer",) if optimizer is not None else ()):
        try:
            files[name] = load_file(str(directory / f"{name}.safetensors"))
        except Exception as e:  # noqa: BLE001  (safetensors raises its own error type for a damaged header)
            raise bad(f"{name}.safetensors", e) from None
    try:
        state = json.loads((directory / "state.json").read_text())
    except (OSError, ValueError) as e:
        raise bad("state.json", e) from None
    if not isinstance(state, dict) or any(k not in state for k in needs):
        raise bad("state.json", f"it holds no {', '.join(needs)}")
    if any(k in state and not isinstance(state[k], int) for k in ("step", "epoch")):
        raise bad("state.json", "its step or epoch is not a whole number")
    for key, kind in (("loader", dict), ("data", str), ("best", (dict, type(None)))):
        if key in state and not isinstance(state[key], kind):
            raise bad("state.json", f"its {key} is not what a run saves")
    cpu = files["rng"].get("cpu")
    if cpu is None or cpu.dtype != torch.uint8 or cpu.shape != torch.get_rng_state().shape:
        raise bad("rng.safetensors", "no cpu generator state of this torch's size")
    try:
        model.load_state_dict(files["model"])
    except RuntimeError as e:
        raise bad("model.safetensors", str(e).splitlines()[0]) from None
    if optimizer is not None:
        try:
            load_optimizer_tensors(optimizer, files["optimizer"])
        except (KeyError, ValueError, RuntimeError, IndexError) as e:
            raise bad("optimizer.safetensors", f"{type(e).__name__}: {e}") from None
    rng = files["rng"]
    torch.set_rng_state(rng["cpu"])
    if torch.cuda.is_available() and "cuda0" in rng:
        torch.cuda.set_rng_state_all([rng[f"cuda{i}"] for i in range(torch.cuda.device_count()) if f"cuda{i}" in rng])
    return state


def keep_dataset_metadata(demos: Path, dst: Path) -> None:
    """Copy the demos' manifest, stats and index (kilobytes) into the run: evaluation and the policy expert need
    the observation layout, the normalisation and the demo seeds, not the shards."""
    dst.mkdir(exist_ok=True)
    for name in ("manifest.json", "stats.json", "index.parquet"):
        if (demos / name).exists():
            shutil.copyfile(demos / name, dst / name)
