"""Where the builders' units of work run: `local` (a process pool on this machine, the default) or `ray` (tasks
on a Ray cluster, the optional `.[ray]` extra).

    with task_pool("ray", workers=8, initializer=setup, initargs=(cfg,), address=None) as pool:
        futures = {pool.submit(work, unit): unit for unit in units}   # concurrent.futures.Future each
        done, _ = concurrent.futures.wait(futures, return_when=FIRST_COMPLETED)

Both engines give the same Future interface, so a builder submits its units (ScanNet chunks, collection attempts,
trajectories to convert) and keeps the ordering and the manifest itself: the output is the same bytes whichever
engine ran the units. A unit's own exception comes back as itself (a `ConfigError` raised in a Ray task is a
`ConfigError` in the driver); a unit the engine lost (its worker process or node died more often than Ray
retries) comes back as `UnitLost`, which the builders report by name like a bad scene.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, wait
from contextlib import contextmanager
from typing import Literal

from ..errors import DprDataError

Engine = Literal["local", "ray"]
ENGINES = ("local", "ray")


class EngineError(DprDataError):
    """An engine cannot be used as asked: Ray not installed, a cluster address that does not answer, ..."""


class UnitLost(DprDataError):
    """A unit of work the engine could not finish (its worker died on every retry)."""


@contextmanager
def engine_session(engine: Engine, workers: int = 0, address: str | None = None) -> Iterator[None]:
    """The engine of one run, made ready before the builder writes anything (Ray installed, its cluster
    connected, or a local one started) and closed after it; the builder's task_pool calls within use it."""
    if engine == "local":
        yield
    elif engine == "ray":
        from .ray_engine import ray_session

        with ray_session(workers, address):
            yield
    else:
        raise EngineError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")


@contextmanager
def task_pool(engine: Engine, workers: int, initializer: Callable | None = None, initargs: tuple = (),
              address: str | None = None, preload: tuple[str, ...] = ()) -> Iterator:
    """A pool with `submit(fn, *args) -> Future` and `capacity`, the units it runs at once: `workers`, or with 0
    every core (local) or every CPU of the cluster (ray). See the module doc.
    `initializer(*initargs)` runs once in each worker process before its first unit (the local engine's
    processes, or each Ray worker process that picks up a unit). `address`: the Ray cluster (else RAY_ADDRESS,
    else a local Ray started for the run with `workers` CPUs); ignored by the local engine. `preload`: modules
    the local engine's forkserver imports once for all its workers (see engines.local)."""
    if engine == "local":
        import os

        from .local import worker_pool

        workers = workers or len(os.sched_getaffinity(0))
        with worker_pool(workers, initializer=initializer, initargs=initargs, preload=preload) as pool:
            pool.capacity = workers
            yield pool
    elif engine == "ray":
        from .ray_engine import ray_pool

        with ray_pool(workers, initializer, initargs, address) as pool:
            yield pool
    else:
        raise EngineError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")


_END = object()


def run_units(pool, fn: Callable, units: Iterable, args: Callable[[object], tuple], in_flight: int) -> Iterator[
        tuple[object, Future]]:
    """Submit `fn(*args(unit))` for each unit through `pool`, at most `in_flight` at once (the rest not yet
    submitted, so an early stop leaves them undone), and yield (unit, future) as each finishes. Closing the
    generator early (a break) cancels what is submitted and not yet running. (Not on an error: the local pool
    then terminates its workers, and futures cancelled under it would trip concurrent.futures' manager thread.)"""
    todo = iter(units)
    running: dict[Future, object] = {}
    try:
        while True:
            while len(running) < in_flight and (u := next(todo, _END)) is not _END:
                running[pool.submit(fn, *args(u))] = u
            if not running:
                return
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                yield running.pop(f), f
    except GeneratorExit:  # the caller stopped early; on an error or Ctrl-C the pool itself ends its workers
        for f in running:
            f.cancel()
        raise
