"""Deterministic fault injection, for tests of resume: with DPR_FAULT=POINT:N in the environment, this process
SIGKILLs itself the N-th time it reaches POINT, so a kill lands at a known place instead of wherever a poll of
the output happened to catch the run.

The points (each in the main process only):
- `unit`: build-scannet has taken in a unit's result (a scene chunk staged).
- `checkpoint`: a trainer (pretrain, bc, rl) has made a checkpoint `last`.

    DPR_FAULT=checkpoint:2 dpr-train bc ...   # killed right after its second epoch is committed
"""

from __future__ import annotations

import os
import signal

from .errors import ConfigError

ENV = "DPR_FAULT"

_reached: dict[str, int] = {}


POINTS = ("unit", "checkpoint")


def _asked() -> tuple[str, int] | None:
    spec = os.environ.get(ENV, "")
    if not spec:
        return None
    where, _, count = spec.partition(":")
    if where not in POINTS or not (count == "" or (count.isdigit() and int(count) >= 1)):
        raise ConfigError(f"{ENV}={spec!r}: expected POINT or POINT:N with POINT one of {', '.join(POINTS)} "
                          "and N >= 1 (or unset it)")
    return where, int(count or 1)


def point(name: str) -> None:
    """Count a pass through `name`; SIGKILL this process if DPR_FAULT asks for it here now."""
    asked = _asked()
    if asked is None or asked[0] != name:
        return
    _reached[name] = _reached.get(name, 0) + 1
    if _reached[name] >= asked[1]:
        os.kill(os.getpid(), signal.SIGKILL)
