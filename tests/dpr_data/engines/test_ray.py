"""The Ray engine on a real local 2-CPU Ray: the same bytes as the local engine for build-scannet, collect-demos
and convert-demos, a worker killed mid-task retried, a unit lost past the retries named, bad addresses one line."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import wait
from pathlib import Path

import psutil
import pytest

from dpr_data.engines import EngineError, UnitLost, engine_session, task_pool
from dpr_data.errors import ConfigError
from dpr_data.maniskill.collect import CollectDemosConfig, collect_demos
from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from tests.conftest import MS3_FILE, MS3_PLAN, tree_bytes


@pytest.fixture(scope="module", autouse=True)
def _by_value(ray_local):
    """This module's helpers travel to the Ray workers by value (the workers need not import tests/)."""
    ray_local.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def die_once(marker: str) -> int:
    if not os.path.exists(marker):
        Path(marker).write_text("")
        os.kill(os.getpid(), signal.SIGKILL)  # the worker process dies mid-task
    return os.getpid()


def always_die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def refuse(x: int) -> None:
    raise ConfigError(f"bad value {x}")


def setup(tag: str) -> None:  # process state (functions pickled by value each carry their own module globals)
    os.environ[f"DPR_TEST_INIT_{tag}"] = str(int(os.environ.get(f"DPR_TEST_INIT_{tag}", "0")) + 1)


def initialised(x: int) -> tuple[int, int]:
    return os.getpid(), int(os.environ.get("DPR_TEST_INIT_run", "0"))


def test_a_killed_worker_is_retried_a_lost_unit_is_named_and_errors_come_back_as_themselves(tmp_path):
    with task_pool("ray", 2, initializer=setup, initargs=("run",)) as pool:
        assert pool.capacity == 2
        retried = pool.submit(die_once, str(tmp_path / "marker"))
        assert retried.result(timeout=300) > 0 and (tmp_path / "marker").exists()  # ran again after the kill
        with pytest.raises(ConfigError, match="bad value 3"):  # the unit's own exception, not a RayTaskError
            pool.submit(refuse, 3).result(timeout=300)
        with pytest.raises(UnitLost, match=r"always_die: lost on the Ray cluster after 3 retries"):
            pool.submit(always_die).result(timeout=600)
        got = [f.result(timeout=300) for f in [pool.submit(initialised, i) for i in range(6)]]
        assert all(n == 1 for _, n in got)  # each worker process ran the initializer once, before its first unit


def test_build_scannet_on_ray_is_byte_identical_even_with_a_worker_killed_mid_chunk(sample_source, tmp_path):
    kw = dict(source=sample_source, frame_skip=1, workers=2, progress=False)
    local = build_scannet(BuildScanNetConfig(out=tmp_path / "local", **kw))
    killed: list[int] = []

    def kill_one() -> None:  # the first of this session's Ray workers seen encoding a chunk is killed (SIGKILL)
        deadline = time.time() + 300
        me = psutil.Process()
        while not killed and time.time() < deadline and not done.is_set():
            for p in me.children(recursive=True):  # this test's Ray (started by the pytest process), no other
                try:
                    if p.cmdline()[:1] and p.cmdline()[0].startswith("ray::process_chunk"):
                        p.kill()
                        killed.append(p.pid)
                        break
                except psutil.Error:  # gone meanwhile
                    continue
            time.sleep(0.005)

    done = threading.Event()
    killer = threading.Thread(target=kill_one)
    killer.start()
    try:
        on_ray = build_scannet(BuildScanNetConfig(out=tmp_path / "ray", engine="ray", **kw))
    finally:
        done.set()
        killer.join()
    assert local.ok and on_ray.ok and killed
    a, b = tree_bytes(tmp_path / "local"), tree_bytes(tmp_path / "ray")
    assert a.keys() == b.keys() and a == b


def test_collect_demos_on_ray_is_byte_identical(tmp_path):
    """State-only attempts (rendering in Ray workers is covered by convert-demos' motion-planning file below)."""
    kw = dict(task="PickCube-v1", num_trajectories=2, workers=2, cameras=False, progress=False)
    collect_demos(CollectDemosConfig(out=tmp_path / "local", **kw))
    collect_demos(CollectDemosConfig(out=tmp_path / "ray", engine="ray", **kw))
    assert tree_bytes(tmp_path / "ray" / "PickCube-v1") == tree_bytes(tmp_path / "local" / "PickCube-v1")


def test_convert_demos_on_ray_is_byte_identical(ms3_demos, ms3_plan_demos, tmp_path):
    """Both paths: a file with observations (read in the tasks), and a motion-planning file without (replayed and
    rendered in the tasks' own envs)."""
    convert_demos(ConvertDemosConfig(file=MS3_FILE, out=tmp_path / "a", workers=2, engine="ray", progress=False))
    assert tree_bytes(tmp_path / "a" / ms3_demos.name) == tree_bytes(ms3_demos)
    convert_demos(ConvertDemosConfig(file=MS3_PLAN, out=tmp_path / "b", count=1, engine="ray", progress=False))
    assert tree_bytes(tmp_path / "b" / ms3_plan_demos.name) == tree_bytes(ms3_plan_demos)


def test_ray_missing_or_an_address_that_does_not_answer_is_one_line_and_nothing_is_written(sample_source, tmp_path,
                                                                                         monkeypatch):
    cmd = [sys.executable, "-m", "dpr_data.cli", "build-scannet", str(sample_source), str(tmp_path / "out"),
           "--engine", "ray", "--no-progress"]
    t = time.time()
    r = subprocess.run(cmd + ["--ray-address", "127.0.0.1:1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and time.time() - t < 30
    assert r.stderr.strip().splitlines()[-1].startswith("dpr-data: error: Ray cluster at 127.0.0.1:1 does not answer")
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()
    r = subprocess.run(cmd + ["--ray-address", "no-port-here"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1] == (
        "dpr-data: error: Ray address 'no-port-here': expected HOST:PORT, ray://HOST:PORT or auto")
    assert not (tmp_path / "out").exists()
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(EngineError, match=r"needs Ray, which is not installed: pip install 'dpr\[ray\]'"):
        with engine_session("ray", 2):
            pass


def test_the_cli_starts_a_local_ray_for_the_run_when_given_no_address(sample_source, tmp_path):
    """No address and no Ray session in the process: the command starts its own local Ray (a second one beside
    the tests'), builds the same bytes, and shuts it down."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    out = tmp_path / "cli"
    subprocess.run([sys.executable, "-m", "dpr_data.cli", "build-scannet", str(sample_source), str(out), "--engine",
                    "ray", "--workers", "2", "--frame-skip", "2", "--no-progress"], check=True, capture_output=True,
                   env=env, timeout=600)
    ref = build_scannet(BuildScanNetConfig(source=sample_source, out=tmp_path / "local", frame_skip=2, workers=1,
                                           progress=False))
    assert ref.ok and tree_bytes(out) == tree_bytes(tmp_path / "local")


def test_unknown_engine_is_refused():
    with pytest.raises(EngineError, match="--engine must be one of local, ray"):
        with engine_session("spark"):
            pass
    with task_pool("local", 1) as pool:
        assert pool.capacity == 1 and wait([pool.submit(abs, -2)])[0].pop().result() == 2


def test_an_address_that_answers_but_is_not_a_ray_head_is_one_line_at_once(ray_local, monkeypatch):
    """A head's GCS speaks gRPC (an HTTP/2 SETTINGS frame answers the preface); an HTTP/1 server or one that accepts
    and stays silent is refused within the connect timeout, where ray.init would retry it for minutes."""
    import http.server
    import socket
    import threading

    from dpr_data.engines import ray_engine

    gcs = ray_local.get_runtime_context().gcs_address
    host, port = gcs.rsplit(":", 1)
    assert ray_engine._speaks_grpc(host, int(port))  # the real head of the session's local Ray
    monkeypatch.setattr(ray_engine, "CONNECT_TIMEOUT", 2.0)
    web = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    silent = socket.create_server(("127.0.0.1", 0))
    threading.Thread(target=web.serve_forever, daemon=True).start()
    try:
        for server in (web.server_address[1], silent.getsockname()[1]):
            t = time.time()
            with pytest.raises(EngineError, match=f"127.0.0.1:{server} answers, but not as a Ray head"):
                ray_engine._check_answers(f"127.0.0.1:{server}")
            assert time.time() - t < 10
    finally:
        web.shutdown()
        silent.close()


@pytest.mark.parametrize("after_s", [3.0])  # measured there: Ray's agents starting, the leak's moment
def test_ctrl_c_while_the_command_starts_its_own_ray_is_one_line_at_once_and_a_rerun_resumes(sample_source, tmp_path,
                                                                                              after_s):
    """A terminal's Ctrl-C (SIGINT to the whole group) while the command's local Ray is starting (raylet, GCS) or
    its first tasks run: exit 130 with one line within seconds, no Ray process of the run left alive (its agents
    outlived an interrupted start by a minute), and the rerun builds the same bytes as an uninterrupted local build."""
    from tests.conftest import ctrl_c, interruptible

    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    cmd = [sys.executable, "-m", "dpr_data.cli", "build-scannet", str(sample_source), str(tmp_path / "out"),
           "--engine", "ray", "--workers", "2", "--frame-skip", "2", "--no-progress"]
    proc = interruptible(cmd, env=env)
    time.sleep(after_s)
    started = psutil.Process(proc.pid).children(recursive=True)  # GCS, raylet, workers: some in their own groups
    code, err, alive = ctrl_c(proc, deadline_s=30)  # measured: 0.2-4 s

    def running(p) -> bool:
        try:
            return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    alive += [p.pid for p in started if running(p)]
    assert not alive
    if code != 0:  # it may have finished first on a fast machine
        assert code == 130 and err[-1] == "dpr-data: error: interrupted; rerun the same command to resume", err
        assert not any("Traceback" in line for line in err)
    subprocess.run(cmd, check=True, capture_output=True, env=env, timeout=600)
    ref = build_scannet(BuildScanNetConfig(source=sample_source, out=tmp_path / "local", frame_skip=2, workers=1,
                                           progress=False))
    assert ref.ok and tree_bytes(tmp_path / "out") == tree_bytes(tmp_path / "local")
