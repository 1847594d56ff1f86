"""The options of `dpr-data collect-demos` and `convert-demos` (light: the CLI reads them without the simulator,
h5py or torch). Both write the same BC shards through the same output options (`DemosOutput`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

from tyro.conf import Positional

from ..errors import ConfigError
from ..storage import check_in_process, location


@dataclass(frozen=True, kw_only=True)
class DemosOutput:
    """Where and how a demos build writes, and where its units run (none of it changes what is written except
    the shard limits and the depth coding)."""

    out: str
    """Output folder; the task's shards go to OUT/<task>/. A URL (s3://...): built in a local work folder
    ($DPR_WORK_DIR, default ~/.cache/dpr/outputs) and published there when complete."""
    workers: int = 1
    """Worker processes, or Ray tasks at once (ManiSkill on CPU runs one env per process). The output is the same
    whatever this is."""
    engine: Literal["local", "ray"] = "local"
    """Where the units run: this machine's processes, or Ray tasks (the `.[ray]` extra); the same bytes."""
    ray_address: str | None = None
    """--engine ray: the cluster (HOST:PORT, ray://HOST:PORT, auto; else RAY_ADDRESS; else a local Ray)."""
    depth_codec: Literal["png", "zstd"] = "png"
    """With --depth, how each camera's depth is stored: png (<cam>.depth.png, a 16-bit PNG) or zstd
    (<cam>.depth.npy.zst, a uint16 .npy under zstd: smaller and faster to decode; the same values)."""
    shard_max_samples: int = 2000
    """At most this many steps per shard."""
    shard_max_bytes: int = 256 * 2**20
    """At most this many bytes per shard."""
    overwrite: bool = False
    """Replace an output built with other options."""
    progress: bool = True
    """Show a progress bar."""

    VOLATILE = ("out", "workers", "engine", "ray_address", "overwrite", "progress")  # not part of the output's identity

    def _check_positive(self, *names: str) -> None:
        for name in ("workers", "shard_max_samples", "shard_max_bytes", *names):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")

    def _check_depth_codec(self, depth: bool) -> None:
        if self.depth_codec != "png" and not depth:
            raise ConfigError(f"--depth-codec {self.depth_codec} codes the stored depth: add --depth")

    def output_config(self) -> dict:
        """The options that decide what is written: a rerun resumes only if these are equal."""
        d = asdict(self)
        for k in self.VOLATILE:
            d.pop(k)
        if d["depth_codec"] == "png":  # builds from before the option hold PNG depth and do not name it
            d.pop("depth_codec")
        return d


@dataclass(frozen=True)
class CollectDemosConfig(DemosOutput):
    """Collect expert demonstrations of a ManiSkill 3 task into BC shards (two RGB views, named proprio groups)."""

    task: str
    """ManiSkill 3 task id, e.g. PickCube-v1, StackCube-v1."""
    expert: str = "motion-planning"
    """motion-planning (ManiSkill's own Panda solutions), policy:PATH (a dpr-train bc run or checkpoint), rl:RUN
    (a dpr-train rl state expert; dapg:RUN and rlpd:RUN too), or any NAME:PATH registered under the dpr.experts entry points; a
    saved policy is rolled out in the recording env (see experts/policy.py)."""
    num_trajectories: int = 10
    """Successful trajectories to keep."""
    control_mode: str = "pd_ee_delta_pose"
    """Control mode of the recorded actions (the planner acts in pd_joint_pos; converted as ManiSkill's replay tool does)."""
    image_size: int = 128
    """Side of the square camera images."""
    depth: bool = False
    """Also record each camera's depth (uint16 mm)."""
    cameras: bool = True
    """Render the camera views. --no-cameras: a state-only build (seeds, actions, proprioception; no images), the
    demos a state expert (`dpr-train rl`) learns from, made without the renderer (BC needs the images)."""
    shader: Literal["minimal", "default", "rt", "rt-med", "rt-fast"] = "minimal"
    """SAPIEN shader pack of the cameras: minimal (ManiSkill's default for sensors, fastest), default, or the ray
    tracers (rt*: a GPU renderer's job)."""
    max_episode_steps: int = 300
    """Episode limit for the rollouts (motion-planned demos run past the tasks' 50-step default)."""
    seed: int = 0
    """Seeds the attempts' episode seeds and the 8/1/1 split."""
    max_attempts: int = 0
    """Give up after this many attempts (0: 2 * N + 10 for the planner; 3 * N / p, at most 100 * N, for a saved
    policy whose run evaluated it at a success rate p; 3 * N for one that was not)."""
    action_noise: float = 0.0
    """DART-style demos that show corrections: the recording env steps the expert's arm action plus Gaussian noise of
    this std (in the control mode's normalised units, [-1, 1]); each sample's action.npy keeps the expert's own action
    (the correction from the state the noise led to), executed_action.npy what was stepped. 0: no noise."""
    action_noise_rho: float = 0.0
    """Correlation of the noise from one step to the next (AR(1) with stationary std --action-noise: 0 white, 0.8 a
    drift over about 5 steps, as a policy's errors are)."""

    VOLATILE = (*DemosOutput.VOLATILE, "max_attempts")

    def __post_init__(self) -> None:
        if self.expert != "motion-planning":
            from .experts.policy import expert_names

            name, sep, path = self.expert.partition(":")
            if not sep or not path or name not in expert_names():
                raise ConfigError(f"--expert {self.expert!r}: choose motion-planning or NAME:PATH with NAME one of "
                                  f"{', '.join(expert_names()) or '(none registered: reinstall dpr)'}")
        self._check_positive("num_trajectories", "image_size", "max_episode_steps")
        if self.depth and not self.cameras:
            raise ConfigError("--depth needs the cameras: drop --no-cameras")
        self._check_depth_codec(self.depth)
        if not 0 <= self.action_noise <= 1:
            raise ConfigError(f"--action-noise must be in [0, 1] (a std in normalised action units), got {self.action_noise}")
        if not 0 <= self.action_noise_rho < 1:
            raise ConfigError(f"--action-noise-rho must be in [0, 1), got {self.action_noise_rho}")
        if self.action_noise_rho and not self.action_noise:
            raise ConfigError("--action-noise-rho correlates the noise of --action-noise: give --action-noise STD too")

    def output_config(self) -> dict:
        d = super().output_config()
        if not d["action_noise"]:  # a noiseless build is identified as before the options existed
            d.pop("action_noise")
            d.pop("action_noise_rho")
        if d["cameras"]:  # a build with cameras is identified as before the option existed
            d.pop("cameras")
        else:  # nothing is rendered: the camera options change nothing written
            for k in ("image_size", "shader"):
                d.pop(k)
        return d

    @property
    def policy_path(self) -> str | None:
        """PATH of a saved-policy expert NAME:PATH (None for the planner)."""
        return None if self.expert == "motion-planning" else self.expert.partition(":")[2]

    @property
    def expert_name(self) -> str:
        return self.expert.partition(":")[0]

    def attempts_cap(self, success_rate: float | None = None) -> int:
        """The attempt cap for an expert whose evaluated success rate is `success_rate` (None: unknown).

        A saved policy gets 3 * N / p: three times the attempts its rate needs on average. The rate is its run's
        best evaluation (selected among several, so optimistic: the true rate may be half of it), and the
        attempts needed are negative-binomial, their std sqrt(N (1 - p)) / p only a few percent of the mean at
        N = 1000; so a weak expert still delivers N. A rate that is not a number in (0, 1] counts as unknown
        (3 * N), and the cap stays below 100 * N, so a broken expert is still stopped."""
        N = self.num_trajectories
        if self.max_attempts:
            return self.max_attempts
        if self.policy_path is None:
            return 2 * N + 10
        known = isinstance(success_rate, (int, float)) and 0 < success_rate <= 1  # NaN fails both comparisons
        return min(math.ceil(3 * N / success_rate), 100 * N) if known else 3 * N


@dataclass(frozen=True)
class ConvertDemosConfig(DemosOutput):
    """Convert a ManiSkill 2 or 3 trajectory file (.h5 with its .json) into BC shards."""

    file: Positional[str]
    """The .h5 trajectory file; its .json must lie beside it. A path or an fsspec URL (s3://...)."""
    control_mode: str = "pd_ee_delta_pose"
    """For files without observations (replayed here): control mode of the recorded actions."""
    image_size: int = 128
    """For files without observations: side of the rendered square images."""
    depth: bool = False
    """Keep each camera's depth (uint16 mm) where the file or the replay has it."""
    max_episode_steps: int = 300
    """For files without observations: episode limit of the replay."""
    count: int = 0
    """Convert only the first COUNT trajectories of the file (0: all)."""
    seed: int = 0
    """Seeds the 8/1/1 split."""

    def __post_init__(self) -> None:
        if self.count < 0:
            raise ConfigError(f"--count must be >= 0, got {self.count}")
        if why := check_in_process(self.file, self.workers, self.engine, "FILE"):
            raise ConfigError(why)
        self._check_positive("image_size", "max_episode_steps")
        self._check_depth_codec(self.depth)

    def output_config(self) -> dict:
        d = super().output_config()
        d["file"] = location(self.file)
        return d
