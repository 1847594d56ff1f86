"""The fault points the resume tests kill runs at: DPR_FAULT=POINT:N kills at the N-th pass, not before or elsewhere."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest


@pytest.mark.parametrize("spec, passes, killed", [("unit:2", 1, False), ("unit:2", 2, True), ("unit", 1, True),
                                                  ("checkpoint:1", 3, False), ("", 3, False)])
def test_a_process_is_killed_at_the_pass_asked_for_and_only_there(spec, passes, killed):
    code = f"from dpr_data import faults\nfor _ in range({passes}): faults.point('unit')\nprint('survived')"
    r = subprocess.run([sys.executable, "-c", code], env={**os.environ, "DPR_FAULT": spec}, capture_output=True,
                       text=True, timeout=60)
    assert (r.returncode == -signal.SIGKILL) == killed and ("survived" in r.stdout) == (not killed), r.stderr


@pytest.mark.parametrize("spec", ["checkpoint:x", "unit:0", "unit:1:2", "elsewhere:1"])
def test_a_malformed_fault_is_one_line_naming_the_variable(spec, monkeypatch):
    from dpr_data import faults
    from dpr_data.errors import ConfigError

    monkeypatch.setenv("DPR_FAULT", spec)
    with pytest.raises(ConfigError, match=f"DPR_FAULT='{spec}': expected POINT or POINT:N"):
        faults.point("unit")
