"""The state experts shipped in a source checkout's experts/<task>/ (small `dpr-train rl` run folders), as
collect-demos arguments.

    from dpr_models.shipped import expert_for
    expert_for("PickCube-v1")   # "rl:/repo/experts/PickCube-v1" (the algorithm that made it: its config.json)
"""

from __future__ import annotations

from pathlib import Path

EXPERTS = Path(__file__).resolve().parents[1] / "experts"


def expert_for(task: str) -> str | None:
    """`--expert` for the shipped expert of `task`, or None when none is shipped."""
    if not (EXPERTS / task / "config.json").is_file():
        return None
    return f"rl:{EXPERTS / task}"
