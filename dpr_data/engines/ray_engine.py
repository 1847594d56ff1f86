"""The Ray engine: each unit of work is one Ray task asking for one CPU, retried by Ray when its worker process
or node dies (`RETRIES` times, Ray's default), its Future settled in the driver.

The cluster: `address` (or RAY_ADDRESS; `ray://host:port` for Ray Client, `host:port` of a head node, `auto`),
else a local Ray started for the run with `workers` CPUs and shut down after it. A Ray session the caller has
already started (`ray.init()` in a notebook or a test) is used as it is and left running. An address is tried
with a plain TCP connection first, so one that does not answer is one line within CONNECT_TIMEOUT seconds
(ray.init itself would wait for it far longer).

The tasks read their inputs and write their staging files where the driver says, so on a cluster of several
machines the source and the output must be reachable from every node (a shared file system, or object storage
through fsspec URLs). dpr must be installed on the nodes (or shipped with a runtime_env).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Future, InvalidStateError
from contextlib import contextmanager
from urllib.parse import urlsplit

from . import EngineError, UnitLost

RETRIES = 3  # Ray's default max_retries for a task whose worker died
CONNECT_TIMEOUT = 10.0
INSTALL = "pip install 'dpr[ray]' (or: pip install 'ray[data]')"

_TOKEN: str | None = None  # in a Ray worker process: the run whose initializer has run here


def _run(token: str, init: tuple | None, cwd: str, fn: Callable, args: tuple):
    """A unit in a Ray worker: in the driver's working directory where this node has it (relative paths mean
    the same as in the driver on one machine), the run's initializer first if this process has not run it."""
    global _TOKEN
    if os.getcwd() != cwd and os.path.isdir(cwd):
        os.chdir(cwd)
    if init is not None and _TOKEN != token:
        initializer, initargs = init
        initializer(*initargs)
        _TOKEN = token
    return fn(*args)


def _check_answers(address: str) -> None:
    if address in ("auto", "local"):
        return
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or not port:
        raise EngineError(f"Ray address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        grpc = _speaks_grpc(host, port)
    except OSError as e:
        raise EngineError(f"Ray cluster at {address} does not answer ({e.strerror or e}); start one with "
                          "`ray start --head`, or leave out --ray-address to run a local Ray") from None
    if not grpc:  # ray.init would retry such a server for minutes
        raise EngineError(f"{address} answers, but not as a Ray head (no gRPC there: is it the dashboard's port, or "
                          "another service? a head's address is the GCS port `ray start --head` prints, 6379 by default)")


HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes(9)[:3] + b"\x04" + bytes(5)  # + an empty SETTINGS frame


def _speaks_grpc(host: str, port: int) -> bool:
    """Whether the server at host:port answers the HTTP/2 connection preface with a SETTINGS frame, as every gRPC
    server (a Ray head's GCS, a Ray Client server) does at once; an HTTP/1 or silent server does not. OSError when
    nothing accepts the connection within CONNECT_TIMEOUT."""
    with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT) as s:
        try:
            s.sendall(HTTP2_PREFACE)
            head = b""
            while len(head) < 9:
                chunk = s.recv(9 - len(head))
                if not chunk:
                    break
                head += chunk
        except (TimeoutError, ConnectionError):
            return False
    return len(head) == 9 and head[3] == 0x04


def _import_ray():
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")  # read at import: not a warning a second while an address is tried
    try:
        import ray
    except ImportError:
        raise EngineError(f"--engine ray needs Ray, which is not installed: {INSTALL}") from None
    return ray


@contextmanager
def _fd2_muted() -> Iterator[None]:
    try:
        sys.stderr.flush()
        saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    except (OSError, ValueError, AttributeError):  # no usable fd 2: run as it is
        yield
        return
    os.dup2(null, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


class RayPool:
    """submit(fn, *args) -> concurrent.futures.Future of fn(*args) run as a Ray task (see the module doc)."""

    def __init__(self, ray, capacity: int, initializer: Callable | None, initargs: tuple):
        self.ray, self.capacity = ray, capacity
        self.token = uuid.uuid4().hex
        self.init = ray.put((initializer, initargs)) if initializer is not None else None
        self.remote = ray.remote(_run)
        self.refs: dict[Future, object] = {}

    def submit(self, fn: Callable, *args) -> Future:
        name = getattr(fn, "__name__", "task")
        # named after the unit's function: the worker shows as ray::<name> in ps and the dashboard
        ref = self.remote.options(num_cpus=1, max_retries=RETRIES, retry_exceptions=False, name=name).remote(
            self.token, self.init, os.getcwd(), fn, args)
        out: Future = Future()
        self.refs[out] = ref
        ref.future().add_done_callback(lambda f: self._settle(f, out, name))
        return out

    def _settle(self, f: Future, out: Future, name: str) -> None:
        exc = self.ray.exceptions
        try:
            result, error = f.result(), None
        except exc.RayTaskError as e:  # the unit itself raised: hand back its own exception
            cause = getattr(e, "cause", None)
            result, error = None, cause if isinstance(cause, BaseException) else e
        except Exception as e:  # noqa: BLE001 - worker/node died past the retries, object lost, cancelled
            result, error = None, UnitLost(f"{name}: lost on the Ray cluster after {RETRIES} retries "
                                           f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})")
        self.refs.pop(out, None)
        try:
            out.set_exception(error) if error is not None else out.set_result(result)
        except InvalidStateError:  # cancelled by the driver meanwhile
            pass

    def cancel_all(self, timeout: float = 60.0) -> None:
        """Cancel what is still queued or running and wait (up to `timeout`) until it has ended, so nothing of
        it writes after the builder has moved on (a force-cancel is asynchronous)."""
        refs = []
        for out, ref in list(self.refs.items()):
            out.cancel()
            try:
                self.ray.cancel(ref, force=True)
                refs.append(ref)
            except Exception:  # noqa: BLE001 - already finished or gone
                pass
        if refs:
            self.ray.wait(refs, num_returns=len(refs), timeout=timeout)


@contextmanager
def ray_session(workers: int, address: str | None) -> Iterator:
    """Ray connected (or a local Ray started) for the block and shut down after it; a session the caller
    started is used as it is and left running."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _check_answers(address)
    local = address in (None, "local")  # a new local Ray ("local"; None would join one `ray start` left running)
    kw = {"num_cpus": workers or len(os.sched_getaffinity(0))} if local else {}
    before = {p.pid for p in _ray_descendants()} if local else set()

    def shutdown() -> None:
        started = [p for p in _ray_descendants() if p.pid not in before] if local else []
        try:
            ray.shutdown()
        finally:
            if local:
                _end(started, before)

    try:
        with _fd2_muted():  # Ray's C++ client logs each retry of an address that is not a Ray head to fd 2
            ray.init(address="local" if local else address, include_dashboard=False, logging_level=logging.WARNING,
                     log_to_driver=False, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        shutdown()
        raise EngineError(f"Ray at {address or 'a local instance'}: cannot start or connect "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    except BaseException:  # a Ctrl-C while the local Ray starts: what it started so far goes with it
        shutdown()
        raise
    try:
        yield ray
    finally:
        shutdown()


def _is_ray(p) -> bool:
    """A process of Ray's own: its executables (GCS, raylet), a worker (named ray::...), or Python running a
    module of the installed ray package (its agents, log monitor)."""
    import psutil

    try:
        cmd = p.cmdline()
    except psutil.Error:
        return False
    if not cmd:
        return False
    package = os.path.dirname(_import_ray().__file__) + os.sep
    return (os.path.basename(cmd[0]) in ("raylet", "gcs_server") or cmd[0].startswith("ray::")
            or any(arg.startswith(package) for arg in cmd[1:3]))


def _ray_descendants(of=None) -> list:
    """The descendants of `of` (this process) that are Ray's."""
    import psutil

    try:
        children = (of or psutil.Process()).children(recursive=True)
    except psutil.Error:
        return []
    return [p for p in children if _is_ray(p)]


def _end(processes: list, spare: set[int]) -> None:
    """End what the local Ray started that ray.shutdown() left running (interrupted while it started, its
    dashboard and runtime-env agents outlived the raylet by about a minute, measured), with whatever those
    started since (pids in `spare`, alive before the run's Ray, aside): SIGTERM first (Ray's processes clean up
    on it), SIGKILL a second later."""
    import psutil

    _, alive = psutil.wait_procs(processes, timeout=0.2)
    seen = {p.pid for p in alive}
    for p in list(alive):
        for child in _ray_descendants(p):
            if child.pid not in seen and child.pid not in spare:
                seen.add(child.pid)
                alive.append(child)
    for signal_them in ("terminate", "kill"):
        for p in alive:
            try:
                getattr(p, signal_them)()
            except psutil.Error:
                pass
        _, alive = psutil.wait_procs(alive, timeout=1.0)


@contextmanager
def ray_pool(workers: int, initializer: Callable | None, initargs: tuple, address: str | None) -> Iterator[RayPool]:
    with ray_session(workers, address) as ray:
        pool = RayPool(ray, workers or max(1, int(ray.cluster_resources().get("CPU", 1))), initializer, initargs)
        try:
            yield pool
        finally:
            pool.cancel_all()
