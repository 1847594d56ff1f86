"""Worker processes that a Ctrl-C ends cleanly: one line from the main process, no worker tracebacks.

    with worker_pool(4, initializer=setup, initargs=(cfg,)) as pool:
        futures = [pool.submit(work, t) for t in tasks]

A terminal's Ctrl-C sends SIGINT to every process of the foreground group, so each worker would raise its own
KeyboardInterrupt (a traceback each, mid-import or mid-task) and the pool would break under the main process
(concurrent.futures' InvalidStateError). Here the workers are started with SIGINT ignored (a disposition they
inherit, so even their start-up imports are covered); the main process alone sees the interrupt, and on it (or on
any error) the pool's workers are terminated at once rather than waited for. Whatever they had finished is
already on disk (every writer stages atomically), so a rerun resumes.

Workers are forked by a forkserver: a clean process (not this one: no threads, no CUDA, no simulator) that
imports the modules named by `preload` once (ManiSkill with torch costs about 10 s of CPU a process here), so
each worker starts in a fraction of a second instead of importing them again as a spawned one would; a
pool, an evaluation or a test started again and again pays the imports once. The server starts with SIGINT
ignored, so its workers do from their first instruction. Each worker takes the main process's environment
as it is when its pool starts (as a spawned one would); only modules the server imported read theirs once,
when it started.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
import multiprocessing.resource_tracker
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager

from ..errors import DprDataError

SIMULATOR = "dpr_data.maniskill.preload"  # ManiSkill's tasks, under the environment runtime.prepare() sets

_PRELOAD: set[str] = set()


def preload(*modules: str) -> None:
    """Add modules for the forkserver to import once, before it forks any worker (until it has started; a
    running server keeps what it has and its workers import the rest themselves)."""
    _PRELOAD.update(modules)


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT blocked, then ignored, for processes started inside (they inherit the ignored disposition and the
    blocked mask); a Ctrl-C in the meantime stays pending (Linux queues a blocked signal even while it is
    ignored) and is raised once the handler is back and the signal unblocked. Only the main thread may set
    handlers: elsewhere SIGINT is only blocked (in this thread, and so in what it starts)."""
    main = threading.current_thread() is threading.main_thread()
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextmanager
def _environment(**values: str | None) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in values}
    try:
        for k, v in values.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        yield
    finally:
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)


def process_context(modules: Iterable[str] = ()) -> multiprocessing.context.BaseContext:
    """The multiprocessing context every worker of this project starts from (see the module doc): the
    forkserver, started now if it is not running, having imported `modules` and whatever preload() named.

    The server is a `python -c` process: it would find modules first in its working directory and ignore this
    process's sys.path, so it starts with this sys.path (PYTHONPATH, PYTHONSAFEPATH: no working directory), and
    it imports the modules through _forkserver_preload, best effort: a module that fails to import there is
    imported (and its error reported) by the worker that needs it, rather than ending the server."""
    preload(*modules)
    multiprocessing.set_forkserver_preload([f"{__package__}._forkserver_preload"])
    multiprocessing.resource_tracker.ensure_running()  # first: its own start unblocks SIGINT when done
    with _sigint_ignored(), _environment(PYTHONPATH=os.pathsep.join(p for p in sys.path if p), PYTHONSAFEPATH="1",
                                         DPR_FORKSERVER_PRELOAD=",".join(sorted(_PRELOAD))):
        multiprocessing.forkserver.ensure_running()
    return multiprocessing.get_context("forkserver")


def adopt_environment(environ: dict[str, str]) -> None:
    """Make this (forked) worker's environment the main process's, as given: a forkserver's children inherit
    the server's, fixed when it started."""
    if environ != os.environ:
        os.environ.clear()
        os.environ.update(environ)


_INIT_FAILURE: Exception | None = None  # in a worker: what its initializer raised


def _start(initializer: Callable | None, initargs: tuple, environ: dict[str, str]) -> None:
    global _INIT_FAILURE
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    adopt_environment(environ)
    _INIT_FAILURE = None
    if initializer is not None:
        try:
            initializer(*initargs)
        except Exception as e:  # noqa: BLE001 - kept for the units: raised here it would only break the pool
            _INIT_FAILURE = e


def _call(fn: Callable, args: tuple, kwargs: dict):
    if _INIT_FAILURE is not None:
        raise _INIT_FAILURE
    return fn(*args, **kwargs)


class _Pool(ProcessPoolExecutor):
    """Each unit raises its worker's initializer error, if it had one, as the unit's own (as a Ray task does):
    concurrent.futures would break the whole pool on it and lose the message (BrokenProcessPool)."""

    def submit(self, fn, /, *args, **kwargs):
        return super().submit(_call, fn, args, kwargs)


def _noop() -> None:
    return None


@contextmanager
def startup_errors(what: str, error: type[Exception]) -> Iterator[None]:
    """Around a worker initializer's work: a failure to start (a bad control mode, renderer, checkpoint) becomes
    one line the main process can print. A DprDataError passes as it is; anything else is raised as
    `error`("WHAT: Type: the message's first non-blank line"), its chain dropped (worker_pool and Ray raise it from each unit)."""
    try:
        yield
    except DprDataError:
        raise
    except Exception as e:  # noqa: BLE001 - any start-up failure is reported, as one line
        first = next((line.strip() for line in str(e).splitlines() if line.strip()), "")  # a driver's may run on
        raise error(f"{what}: {type(e).__name__}" + (f": {first}" if first else "")) from None


@contextmanager
def worker_pool(workers: int, initializer: Callable | None = None, initargs: tuple = (),
                preload: Iterable[str] = ()) -> Iterator[ProcessPoolExecutor]:
    """A ProcessPoolExecutor of `workers` processes forked by the forkserver, `preload` imported there once
    (see the module doc). An exception `initializer` raises comes back from each unit the worker would have run,
    as that unit's own."""
    ctx = process_context(preload)
    pool = _Pool(workers, mp_context=ctx, initializer=_start,
                               initargs=(initializer, initargs, dict(os.environ)))
    try:
        with _sigint_ignored():  # every worker starts now (forkserver contexts would start them one by one later)
            launch = getattr(pool, "_launch_processes", None)
            launch() if launch is not None else pool.submit(_noop)
        yield pool
    except BaseException:
        terminate(pool)
        raise
    pool.shutdown(wait=True)


def terminate(pool: ProcessPoolExecutor) -> None:
    """End the pool's workers now (their queued and running tasks are dropped) and reap them."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    # concurrent.futures (3.11) sets BrokenProcessPool on every pending future once its workers are gone, and raises
    # InvalidStateError in its manager thread for one already cancelled: forget those first
    pending = getattr(pool, "_pending_work_items", {})
    for k, item in list(pending.items()):
        if item.future.cancelled():
            pending.pop(k, None)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=10)
    pool.shutdown(wait=True)
