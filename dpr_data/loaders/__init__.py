"""Loaders: the public API through which training code (dpr_models) reads shards.

    pretrain_loader(path, split, batch_size=..., resolution=..., seed=..., num_workers=...)   two-view ScanNet batches
    bc_loader(path, split, batch_size=..., seed=..., num_workers=..., normalize=True)           BC batches
    pair_loader(path, split, batch_size=..., resolution=..., overlap=(0.3, 0.7))   two frames of a scene (Pri3D)
    FinishViews()(batch, device, resolution)   the device half of any pretrain_loader augment mode
Both return a ShardLoader: DDP-aware (equal batches on every rank), epoch-aware, resumable (state_dict).
    OnlineObservations(path)   a demos dataset's simulator, observed through the same transform (evaluation)
    demo_trajectories(path, split)   whole demo trajectories (seed, actions): what RL experts replay
    demo_info(path, split)   the same build's task, control mode, robot, horizon, from its manifest alone
    make_state_env(task, control_mode, steps), check_task(task)   the simulator as RL experts see it
    check_action_size(env, n, where)   a policy's action width against an env's, before any rollout
    ray_dataset(path, split)   a split as a Ray Data dataset, rows decoded by our decoders (the `.[ray]` extra)
    location(path_or_url)   one canonical spelling of a folder or URL (what --resume compares)
    ShardRoot(path_or_url)   a build's folder or URL: its manifest(), its files read by relative path
    FeatureTable(keys, features, proprio, goal, action, shards)   a split's per-sample arrays in memory, which
        bc_loader(features=...) reads in place of the shards (a frozen encoder's cached output)
    worker_pool(n, initializer, initargs, preload=())   worker processes forked by a forkserver that imported
        `preload` once (SIMULATOR: ManiSkill); Ctrl-C ends them quietly. process_context(modules), adopt_environment(env):
        the same for other process starters (RL env processes); startup_errors(what, error): an initializer's
        failure as one line
"""

from ..errors import DprDataError as DataError  # what a bad path or manifest raises, for callers to report

# Names are imported on first use (PEP 562), so importing a light submodule (dpr-data's CLI reads doctor.py's
# options) never pulls in torch.
_WHERE = {
    "bc_loader": ".bc", "check_has_images": ".bc", "DecodeError": "..shards.decode", "decode_jpeg": "..shards.decode", "decode_member": "..shards.decode", "frame_members": "..shards.decode", "FinishViews": ".device",
    "OnlineObservations": ".online", "check_action_size": ".online", "check_task": ".online",
    "make_state_env": ".online", "pair_loader": ".pairs", "PairLoader": ".pairs", "pretrain_loader": ".pretrain", "location": ".root", "ShardRoot": ".root", "fingerprint": ".root", "rebuilt": ".root", "FeatureTable": ".features", "ShardLoader": ".stream",
    "ray_dataset": ".ray_data", "decode_sample": ".ray_data",
    "worker_pool": "..engines.local", "process_context": "..engines.local", "adopt_environment": "..engines.local",
    "startup_errors": "..engines.local", "SIMULATOR": "..engines.local",
    "DemoTrajectories": ".trajectories", "DemoTrajectory": ".trajectories", "demo_trajectories": ".trajectories", "demo_info": ".trajectories",
}

__all__ = ["DataError", *_WHERE]


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    value = getattr(import_module(_WHERE[name], __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
