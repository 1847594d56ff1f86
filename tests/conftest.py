"""Shared test data: ScanNet's own fixture (../shared/fixtures) and a small procedural sample source."""

from __future__ import annotations

import importlib.util
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DPR_SHARED", REPO.parent / "shared"))
FIXTURES = SHARED / "fixtures"

SCANNET_FIXTURE = FIXTURES / "scannet" / "scans" / "scene0707_00"


def script(rel: str):
    """A module of the repository outside the packages (pipelines/NAME.py, pipelines/reference/...), loaded from
    its file once: the tests import scripts without putting pipelines/ on sys.path."""
    name = "dpr_script_" + rel.removesuffix(".py").replace("/", "_")
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / rel)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # before it runs: its dataclasses look themselves up there
        spec.loader.exec_module(module)
    return sys.modules[name]


if os.environ.get("PYTEST_XDIST_WORKER") is not None:
    # `make test` runs one pytest worker per core, and many tests start processes of their own: one OpenMP
    # thread each (torch's intra-op pool, inherited by the processes they start) rather than one per core, whose
    # threads then spin and wait for cores the other workers hold (the policy and pretraining tests ran 3-4x
    # slower so; the suite went from 26 to 18 minutes with this and the kept renderer of make_env)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

# One forkserver forks every worker process of the session (dpr_data.engines.local): the simulator and the
# modules its workers run imported there once, whichever test starts it first
from dpr_data.engines.local import SIMULATOR, preload  # noqa: E402

preload(SIMULATOR, "dpr_data.maniskill.collect", "dpr_data.maniskill.convert", "dpr_models.rl.envs",
        "dpr_models.bc.evaluate")

MS2_FILE = FIXTURES / "maniskill2" / "PickCube-v0.rgbd.pd_ee_delta_pose.h5"  # two cameras + depth, ManiSkill 2
MS3_FILE = FIXTURES / "maniskill3" / "PickCube-v1.rgb.pd_ee_delta_pose.h5"  # one camera, ManiSkill 3 (runs here)
MS3_PLAN = FIXTURES / "maniskill3" / "PickCube-v1.motionplanning.h5"  # no observations: replayed and rendered here
SAMPLE_SCENES = {"scene0000_00": "train", "scene0011_00": "val"}
SAMPLE_FRAMES = 22  # frame 20 has lost tracking (see dpr_data/scannet/sample.py)


# The tiers (markers, registered in pyproject.toml). `make test-fast` runs what has none of them (no simulator, no
# Ray, no S3 server, no whole pipeline); `make test` all but `slow`. A test is put in a tier by the fixtures it
# uses (their whole closure) or by its module (SIM_MODULES: modules that make envs themselves); under
# DPR_TEST_TIER=fast, importing the simulator or Ray in this process fails the test, so a missing mark shows.
SIM_FIXTURES = {"ms3_demos", "ms3_demos_64", "ms2_demos", "ms3_plan_demos", "pickcube", "dart_pickcube"}
RENDER_FIXTURES = {"pickcube", "ms3_plan_demos"}  # they render cameras (the others convert recorded pixels or have none)
LOCAL_FIXTURES = {  # module-local fixtures that convert or collect demos: {module: {fixture: tiers}}
    "tests/dpr_data/loaders/test_short_shards.py": {"demos": ("sim",)},
    "tests/dpr_data/loaders/test_bc.py": {"rgbd_dir": ("sim",)},
}
PARAMS = {("carded", "demos"): ("sim",)}  # a fixture parameter that asks for a sim fixture by name
BY_NODE = {  # nodeid prefixes (a module, or one test) whose tests make envs or use Ray themselves
    "tests/dpr_data/maniskill/test_collect.py": ("sim", "render"),
    "tests/dpr_data/maniskill/test_convert.py": ("sim", "render"),
    "tests/dpr_data/maniskill/test_runtime.py": ("sim",),
    "tests/dpr_data/loaders/test_online.py": ("sim", "render"),
    "tests/dpr_data/test_fuzz.py::test_trajectory_converter_fuzz": ("sim",),
    "tests/dpr_data/shards/test_paths_inside.py::test_a_manifest_path_outside_the_build_is_refused_by_every_command":
        ("ray",),
    "tests/dpr_models/bc/test_train.py": ("sim", "render"),
    "tests/dpr_models/bc/test_expert.py": ("sim", "render"),
    "tests/dpr_models/bc/test_shipped.py": ("sim", "render"),
    "tests/dpr_models/rl/test_expert.py": ("sim", "render"),
    "tests/dpr_models/rl/test_networks.py": ("sim",),
    "tests/dpr_models/rl/test_shipped.py": ("sim",),
    "tests/dpr_models/rl/test_train.py": ("sim",),
    "tests/dpr_models/rl/test_demo_start_probe.py": ("sim",),
    "tests/pipelines/test_expert_stages.py": ("sim",),
    "tests/dpr_data/engines/test_ray.py::test_collect_demos_on_ray_is_byte_identical": ("sim",),  # state-only
    "tests/e2e/test_paper_table.py::test_grid_runs_tabulates_plots_and_resumes": ("render",),  # it evaluates
    "tests/dpr_data/loaders/test_unfinished.py::test_every_loader_names_an_unfinished_build": ("ray",),
    "tests/dpr_data/loaders/test_short_shards.py::test_every_whole_split_reader_refuses_a_cut_shard_by_name": ("ray",),
}
TIERS = ("sim", "render", "ray", "s3", "e2e")


def tiers_of(item) -> set[str]:
    path = item.nodeid.split("::")[0]
    used = set(item.fixturenames)
    tiers = {t for prefix, ts in BY_NODE.items() if item.nodeid.startswith(prefix) for t in ts}
    tiers |= {t for name, ts in LOCAL_FIXTURES.get(path, {}).items() if name in used for t in ts}
    params = getattr(getattr(item, "callspec", None), "params", {})
    tiers |= {t for (name, value), ts in PARAMS.items() if params.get(name) == value for t in ts}
    tiers |= {"sim"} if used & SIM_FIXTURES else set()
    tiers |= {"render"} if used & RENDER_FIXTURES else set()
    tiers |= {"ray"} if "ray_local" in used or Path(path).stem.startswith("test_ray") else set()
    tiers |= {"s3"} if "s3_server" in used else set()
    tiers |= {"e2e"} if path.startswith("tests/e2e/") else set()
    return tiers


# Session fixtures whose build takes about a minute, with the file that builds them: their users elsewhere run on
# that file's worker, after the build, rather than idle on another worker until it is done (built_once's lock)
HOMES = {"pickcube": "tests/dpr_data/maniskill/test_collect.py"}


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the groups (xdist < 3.9 reads them there)
def pytest_collection_modifyitems(config, items):
    """Each test gets its tiers' markers. Under pytest-xdist (`make test`: --dist loadgroup) each file's tests run
    on one worker, as --dist loadfile would place them, so its module fixtures are built once; the files that use
    the session's local Ray share one worker, so no two Rays start at once on the machine; the users of a fixture
    in HOMES run with the file that builds it."""
    for item in items:
        for tier in sorted(tiers_of(item)):
            item.add_marker(getattr(pytest.mark, tier))
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        home = next((f for name, f in HOMES.items() if name in item.fixturenames), None)
        group = "ray" if "ray_local" in item.fixturenames else home or item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))


def free_port() -> str:
    """A TCP port nobody listens on now, for a test's torch.distributed rendezvous."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The folder of a read-only session fixture, `build(folder)` run once per test session: under pytest-xdist
    the first worker to ask builds it (under a file lock) and the others wait and reuse it, rather than each
    worker building its own."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    from filelock import FileLock

    folder = tmp_path_factory.getbasetemp().parent / name  # the run's temp root, shared by its workers
    done = folder.with_name(f"{name}.done")
    with FileLock(f"{folder}.lock"):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # a worker that failed half-way: built again
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def scannet_fixture() -> Path:
    """ScanNet-written scene0707_00 (its C++ writer): raw colour, zlib depth, frame 3 with a -inf pose."""
    if not (SCANNET_FIXTURE / "scene0707_00.sens").is_file():
        pytest.skip(f"ScanNet fixture missing at {SCANNET_FIXTURE} (set DPR_SHARED)")
    return SCANNET_FIXTURE


@pytest.fixture(scope="session")
def sample_source(tmp_path_factory) -> Path:
    """A two-scene ScanNet-layout source (train + val), JPEG 1296x968 colour, zlib 640x480 depth."""
    from dpr_data.scannet.sample import make_sample

    return built_once(tmp_path_factory, "sample", lambda d: make_sample(d / "source", frames=SAMPLE_FRAMES,
                      scenes=SAMPLE_SCENES, progress=False)) / "source"


@pytest.fixture(scope="session")
def shards_skip2(sample_source, tmp_path_factory) -> Path:
    """The sample built with --frame-skip 2 (10 train frames), shared by the pretraining and frame-pair tests:
    read only."""
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    return built_once(tmp_path_factory, "skip2", lambda d: build_scannet(BuildScanNetConfig(
        source=sample_source, out=d / "shards", frame_skip=2, workers=1, progress=False))) / "shards"


@pytest.fixture(scope="session")
def zstd_skip2(sample_source, tmp_path_factory) -> Path:
    """The sample built as shards_skip2 is, its depth as depth.npy.zst (--depth-codec zstd): read only."""
    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig

    return built_once(tmp_path_factory, "zstd-skip2", lambda d: build_scannet(BuildScanNetConfig(
        source=sample_source, out=d / "shards", frame_skip=2, workers=1, depth_codec="zstd", progress=False))) / "shards"


@pytest.fixture
def source_copy(sample_source, tmp_path) -> Path:
    """A private copy of the sample source, for tests that damage it."""
    dst = tmp_path / "source"
    shutil.copytree(sample_source, dst)
    return dst


def _converted(file: Path, tmp_path_factory, name: str, task: str, **kw) -> Path:
    """The task folder of `file` converted."""
    from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos

    if not file.exists():
        pytest.skip(f"fixture missing: {file}")

    def build(d: Path) -> None:
        assert convert_demos(ConvertDemosConfig(file=file, out=d, progress=False, **kw)).task == task

    return built_once(tmp_path_factory, name, build) / task


@pytest.fixture(scope="session")
def ms2_demos(tmp_path_factory) -> Path:
    """ManiSkill 2's PickCube-v0 file converted (read-only: copy it to damage it)."""
    return _converted(MS2_FILE, tmp_path_factory, "ms2-demos", "PickCube-v0")


@pytest.fixture(scope="session")
def ms3_plan_demos(tmp_path_factory) -> Path:
    """ManiSkill 3's PickCube-v1 motion-planning file (no observations), its first trajectory replayed, rendered
    and converted by one local process (read-only)."""
    return _converted(MS3_PLAN, tmp_path_factory, "ms3-plan-demos", "PickCube-v1", count=1)


@pytest.fixture(scope="session")
def ms3_demos(tmp_path_factory) -> Path:
    """ManiSkill 3's PickCube-v1 replay file converted (read-only: copy it to damage it)."""
    return _converted(MS3_FILE, tmp_path_factory, "ms3-demos", "PickCube-v1")


@pytest.fixture(scope="session")
def ms3_demos_64(tmp_path_factory) -> Path:
    """ManiSkill 3's PickCube-v1 replay file with its camera's images area-resized from 128 to 64 px (its
    intrinsics scaled with them), converted (read-only): for the BC tests, where the pixels are not the point and
    a training epoch at 64 px costs a quarter of one at 128 px."""
    if not MS3_FILE.exists():
        pytest.skip(f"fixture missing: {MS3_FILE}")

    def build(d: Path) -> None:
        import cv2
        import h5py

        shutil.copy(MS3_FILE.with_suffix(".json"), d)
        with h5py.File(MS3_FILE, "r") as src, h5py.File(d / MS3_FILE.name, "w") as dst:
            for name in src:
                src.copy(src[name], dst, name=name)
            for traj in dst.values():
                for cam in traj["obs/sensor_data"]:
                    rgb = traj[f"obs/sensor_data/{cam}/rgb"]
                    small = np.stack([cv2.resize(f, (64, 64), interpolation=cv2.INTER_AREA) for f in rgb[()]])
                    del traj[f"obs/sensor_data/{cam}/rgb"]
                    traj.create_dataset(f"obs/sensor_data/{cam}/rgb", data=small, compression="gzip")
                    traj[f"obs/sensor_param/{cam}/intrinsic_cv"][:, :2] *= 0.5

    folder = built_once(tmp_path_factory, "ms3-file-64", build)
    return _converted(folder / MS3_FILE.name, tmp_path_factory, "ms3-demos-64", "PickCube-v1")


@pytest.fixture(scope="session")
def pickcube(tmp_path_factory):
    """3 motion-planned PickCube-v1 trajectories, collected with one local worker: (task folder, manifest)."""
    from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
    from dpr_data.shards.manifest import read_manifest

    out = built_once(tmp_path_factory, "collect", lambda d: collect_demos(CollectDemosConfig(
        task="PickCube-v1", out=d, num_trajectories=3, workers=1, progress=False)))
    return out / "PickCube-v1", read_manifest(out / "PickCube-v1")


@pytest.fixture(scope="session")
def dart_pickcube(tmp_path_factory):
    """2 state-only PickCube-v1 trajectories stepped with --action-noise 0.05 --action-noise-rho 0.7 (DART):
    (task folder, manifest, the config's options)."""
    from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
    from dpr_data.shards.manifest import read_manifest

    opts = dict(task="PickCube-v1", num_trajectories=2, workers=1, cameras=False, progress=False)
    out = built_once(tmp_path_factory, "dart", lambda d: collect_demos(CollectDemosConfig(
        out=d, **opts, action_noise=0.05, action_noise_rho=0.7)))
    return out / "PickCube-v1", read_manifest(out / "PickCube-v1"), {**opts, "out": str(out)}


@pytest.fixture(scope="session")
def ray_local():
    """A local 2-CPU Ray for the tests of the Ray engine (the builders use it as the caller's session)."""
    import logging

    import ray

    # Ray runs its workers at niceness 15; at 0 they keep pace with the local engine's on a machine shared with
    # other jobs (the tests compare bytes, not speed)
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


def tree_bytes(out: Path) -> dict[str, bytes]:
    """Every file an output folder holds, by relative path (an --overwrite in progress, OUT/.overwrite/, aside):
    two outputs compared byte for byte."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and not p.relative_to(out).as_posix().startswith(".overwrite/")}


def interruptible(cmd, **kw):
    """subprocess.Popen of `cmd` in a new process group with SIGINT at its default (a background job, as the test
    run may be, inherits SIGINT ignored: Ctrl-C would then do nothing), stderr captured as text."""
    import signal
    import subprocess

    return subprocess.Popen(cmd, start_new_session=True, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw)


def killed_at(cmd, fault: str, timeout_s: float = 600) -> None:
    """Run `cmd` with DPR_FAULT=`fault` (dpr_data/faults.py): it must die by SIGKILL at that point; what it started
    (workers, env processes) goes with it, as on a machine that went down."""
    import signal
    import subprocess

    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "DPR_FAULT": fault})
    try:
        assert proc.wait(timeout=timeout_s) == -signal.SIGKILL, f"{cmd[:4]}: not killed at {fault}"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def ctrl_c(proc, deadline_s: float = 60) -> tuple[int, list[str], list[int]]:
    """Send SIGINT to the process group of `proc` (started with start_new_session=True and stderr=PIPE, text), as a
    terminal's Ctrl-C does: (exit code, stderr lines, pids of the group still alive afterwards, zombies aside)."""
    import os
    import signal
    import time

    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=deadline_s)
    alive: list[int] = []
    for _ in range(50):
        alive = []
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and os.getpgid(int(d.name)) == proc.pid:
                    state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
                    if state != "Z":
                        alive.append(int(d.name))
            except (OSError, ProcessLookupError, IndexError):
                continue
        if not alive:
            break
        time.sleep(0.1)
    return proc.returncode, err.strip().splitlines(), alive


@pytest.fixture(scope="session")
def s3_server():
    """A local S3 (moto's server, the real protocol over HTTP) that s3fs, botocore and worker processes
    reach through AWS_ENDPOINT_URL; test credentials in the environment. Yields the endpoint URL."""
    import logging

    pytest.importorskip("s3fs")
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=int(free_port()), verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_SHARED_CREDENTIALS_FILE": "/nonexistent",
           "AWS_CONFIG_FILE": "/nonexistent"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield env["AWS_ENDPOINT_URL"]
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


@pytest.fixture
def s3_bucket(s3_server, request):
    """A fresh bucket on the local S3: its name."""
    import re
    import uuid

    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    name = (re.sub(r"[^a-z0-9-]", "-", request.node.name.lower())[:40].strip("-") + "-" + uuid.uuid4().hex[:8])
    s3fs.S3FileSystem().mkdir(name)
    return name


def keep_sizes_in_manifest(out: Path) -> None:
    """Record each shard's size on disk in OUT's manifest: a test that damages members by rewriting a shard (which
    changes its size) stands for damage that keeps it (bit flips), which only decoding finds; a shard of another size
    than the manifest says is left out whole before reading (tests/dpr_data/loaders/test_short_shards.py)."""
    import json

    m = json.loads((out / "manifest.json").read_text())
    for rec in m["splits"].values():
        for s in rec["shards"]:
            s["num_bytes"] = (out / s["path"]).stat().st_size
    (out / "manifest.json").write_text(json.dumps(m))



class _FastTierGuard:
    """Under DPR_TEST_TIER=fast: an import of the simulator or Ray in this process is an error naming the tier
    the test lacks (a test that needs them belongs to `sim` or `ray`)."""

    BLOCKED = {"mani_skill": "sim", "sapien": "sim", "ray": "ray"}

    def find_spec(self, name, path=None, target=None):
        tier = self.BLOCKED.get(name.split(".")[0])
        if tier is not None:
            raise RuntimeError(f"{name} imported by a test of the fast tier: mark it {tier} (tests/conftest.py)")
        return None


if os.environ.get("DPR_TEST_TIER") == "fast":
    sys.meta_path.insert(0, _FastTierGuard())
