"""Loaders: the public API through which training code (dpr_models) reads shards.

    pretrain_loader(path, split, batch_size=..., resolution=..., seed=..., num_workers=...)   two-view ScanNet batches
    bc_loader(path, split, batch_size=..., seed=..., num_workers=..., normalize=True)           BC batches
    FinishViews()(batch, device, resolution)   the device half of any pretrain_loader augment mode
Both return a ShardLoader: DDP-aware (equal batches on every rank), epoch-aware, resumable (state_dict).
    OnlineObservations(path)   a demos dataset's simulator, observed through the same transform (evaluation)
    demo_trajectories(path, split)   whole demo trajectories (seed, actions): what RL experts replay
    make_state_env(task, control_mode, steps), check_task(task)   the simulator as RL experts see it
    check_action_size(env, n, where)   a policy's action width against an env's, before any rollout
    location(path_or_url)   one canonical spelling of a folder or URL (what --resume compares)
"""

from ..errors import DprDataError as DataError  # what a bad path or manifest raises, for callers to report
from .bc import bc_loader
from .decode import DecodeError, decode_member
from .device import FinishViews
from .online import OnlineObservations, check_action_size, check_task, make_state_env
from .pretrain import pretrain_loader
from .root import location
from .stream import ShardLoader
from .trajectories import DemoTrajectories, DemoTrajectory, demo_trajectories

__all__ = ["bc_loader", "check_action_size", "FinishViews", "OnlineObservations", "pretrain_loader", "ShardLoader",
           "decode_member", "DecodeError", "DataError", "demo_trajectories", "DemoTrajectories", "DemoTrajectory",
           "location", "make_state_env", "check_task"]
