"""pipelines/diagnostics/demo_start_probe.py on a dapg run, as a user runs it."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys

import numpy as np

from dpr_models.rl.demos import DemoTransitions
from tests.conftest import REPO

SCRIPT = REPO / "pipelines" / "diagnostics" / "demo_start_probe.py"


def probe(*args):
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True)


def test_starts_are_the_demos_states_k_steps_before_their_success_and_bad_runs_are_one_line(dapg_run, tmp_path, capsys):
    d = DemoTransitions.load(dapg_run / "demos.safetensors")
    lengths = np.diff(np.append(d.first_steps(), len(d)))  # cut at success: a demo's last step succeeds
    k = int(lengths.min())
    out = tmp_path / "p.json"
    # the control: the demos' own actions from k steps before succeed, after k steps (a state set mid-episode
    # is not bit-exact: contacts settle anew, so a long replay may arrive a step early); a longer offset than a
    # demo has is skipped
    r = probe(dapg_run, "--replay", "--offsets", f"1,{k},{k + 1}", "--steps", k + 2, "--out", out)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [x["demos"] for x in rows] == [len(lengths), len(lengths), int((lengths > k).sum())]
    for x, steps in zip(rows, (1, k, k + 1)):
        assert x["succeeded"] == x["demos"] and all(steps - 2 <= t <= steps for t in x["steps_taken"])
    assert rows[0]["steps_taken"] == [1] * len(lengths)
    # the fit of the policy's mean action to the demos', per action dim, on every demo transition
    import torch

    from dpr_models.rl.expert import load_state_policy

    fit = json.loads(out.read_text())["fit"]
    policy, _ = load_state_policy(dapg_run / "checkpoints" / "000000")
    with torch.no_grad():
        want = ((policy.act(d.obs) - d.actions) ** 2).mean(0).sqrt()
    assert [f["dim"] for f in fit] == list(range(d.actions.shape[1])) and len(fit) == 7
    np.testing.assert_allclose([f["rmse"] for f in fit], want.numpy(), rtol=1e-4)
    assert all(f["r2"] is None or f["r2"] <= 1 for f in fit) and "R²" in r.stdout
    main = _module().main  # in-process from here on (each process start imports torch and ManiSkill)
    assert main([str(dapg_run), "--checkpoint", "last", "--offsets", "1", "--steps", "3", "--demos", "2"]) == 0
    assert "of 2" in capsys.readouterr().out
    run = tmp_path / "run"  # bad runs: one line each
    shutil.copytree(dapg_run / "checkpoints" / "000000", run / "checkpoints" / "000000")
    garbled = tmp_path / "garbled"
    shutil.copytree(run, garbled)
    (garbled / "demos.safetensors").write_bytes(b"\xff" * 64)
    for args in ((tmp_path / "nothing",), (dapg_run, "--checkpoint", "999999"), (garbled,), (run,)):
        assert main([str(x) for x in args]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("demo_start_probe: error: ")
    assert "demos.safetensors" in err[0]


def _module():
    spec = importlib.util.spec_from_file_location("demo_start_probe", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
