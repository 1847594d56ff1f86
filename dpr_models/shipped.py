"""The state experts shipped in a source checkout's experts/<task>/ (small `dpr-train dapg` run folders), as
collect-demos arguments.

    from dpr_models.shipped import expert_for
    expert_for("PickCube-v1")   # "rlpd:/repo/experts/PickCube-v1" (the prefix follows the algorithm that made it)
"""

from __future__ import annotations

import json
from pathlib import Path

EXPERTS = Path(__file__).resolve().parents[1] / "experts"


def expert_for(task: str) -> str | None:
    """`--expert` for the shipped expert of `task`, or None when none is shipped."""
    cfg = EXPERTS / task / "config.json"
    if not cfg.is_file():
        return None
    from dpr_models.rl.expert import family

    return f"{family(json.loads(cfg.read_text())['algo'])}:{EXPERTS / task}"
