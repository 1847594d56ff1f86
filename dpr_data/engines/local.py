"""Worker processes that a Ctrl-C ends cleanly: one line from the main process, no worker tracebacks.

    with worker_pool(4, initializer=setup, initargs=(cfg,)) as pool:
        futures = [pool.submit(work, t) for t in tasks]

A terminal's Ctrl-C sends SIGINT to every process of the foreground group, so each worker would raise its own
KeyboardInterrupt (a traceback each, mid-import or mid-task) and the pool would break under the main process
(concurrent.futures' InvalidStateError). Here the workers are started with SIGINT ignored (a disposition they
inherit, so even their start-up imports are covered); the main process alone sees the interrupt, and on it (or on
any error) the pool's workers are terminated at once rather than waited for. Whatever they had finished is
already on disk (every writer stages atomically), so a rerun resumes.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager


def _start(initializer: Callable | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


def _noop() -> None:
    return None


@contextmanager
def worker_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """A spawn-context ProcessPoolExecutor of `workers` processes (see the module doc)."""
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start,
                               initargs=(initializer, initargs))
    main = threading.current_thread() is threading.main_thread()  # only the main thread may set handlers
    try:
        if main:
            # SIGINT blocked first, then ignored: the workers inherit the ignored disposition, and a Ctrl-C during
            # the launch stays pending (Linux queues a blocked signal even while it is ignored) instead of being
            # lost, so it is raised here, as KeyboardInterrupt, once the handler is back and the signal unblocked.
            # (Only one landing between these two calls, microseconds apart, is discarded by setting SIG_IGN.)
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:  # every worker starts now (spawn contexts would start them one by one later)
            launch = getattr(pool, "_launch_processes", None)
            launch() if launch is not None else pool.submit(_noop)
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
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
