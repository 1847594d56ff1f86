"""pipelines/recipes/plot_runs.py on the shipped PickCube-v1 expert's run, as a user runs it."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys

import pytest
from PIL import Image

from tests.conftest import REPO

SCRIPT = REPO / "pipelines" / "recipes" / "plot_runs.py"
EXPERT = REPO / "experts" / "PickCube-v1"


def plot(*args, cwd=None):
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True, cwd=cwd)


def test_the_table_and_plot_follow_the_runs_metrics(tmp_path):
    if not (EXPERT / "metrics.csv").is_file():
        pytest.skip(f"no shipped expert at {EXPERT}")
    evals = [r for r in csv.DictReader(open(EXPERT / "metrics.csv")) if r["success_rate"]]
    best = max(evals, key=lambda r: (float(r["success_rate"]), -int(r["env_steps"])))
    first = next(r for r in evals if float(r["success_rate"]) >= 0.9)
    # a second run: the same, cut after its third evaluation (its last evaluated row is then the third)
    cut = tmp_path / "cut"
    cut.mkdir()
    rows = list(csv.DictReader(open(EXPERT / "metrics.csv")))
    keep = [r for r in rows if int(r["iteration"]) <= int(evals[2]["iteration"])]
    with open(cut / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, rows[0].keys())
        w.writeheader()
        w.writerows(keep)
    out = tmp_path / "png" / "curves.png"
    r = plot(EXPERT, cut, "--label", "expert", "cut", "--out", out, "--target", "0.9")
    assert r.returncode == 0, r.stderr
    table = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
             for line in r.stdout.splitlines() if line.startswith("| ") and "---" not in line}
    assert table["expert"][:3] == [str(len(evals)), f"{float(best['success_rate']):.0%}", f"{int(best['env_steps']):,}"]
    assert table["expert"][4] == f"{int(first['env_steps']):,}"
    assert table["cut"][0] == "3" and table["cut"][5] == f"{int(evals[2]['env_steps']):,}"
    with Image.open(out) as im:
        assert im.size[0] > 1000 and im.size[1] > 400


def test_a_folder_that_is_not_a_run_and_a_foreign_csv_are_one_line(tmp_path):
    r = plot(tmp_path / "nothing", "--out", tmp_path / "c.png")
    assert r.returncode == 1 and r.stderr.strip() == f"plot_runs: error: {tmp_path / 'nothing'}: no metrics.csv " \
                                                     "(not a dpr-train rl or bc run folder)", r.stderr
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "metrics.csv").write_text("step,loss\n1,0.5\n")
    r = plot(tmp_path / "other", "--out", tmp_path / "c.png")
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "other/metrics.csv: not an rl or bc metrics file" in r.stderr and not (tmp_path / "c.png").exists()
    if (EXPERT / "metrics.csv").is_file():
        shutil.copytree(EXPERT, tmp_path / "e", ignore=shutil.ignore_patterns("checkpoints", "dataset"))
        r = plot(tmp_path / "e", "--label", "a", "b")
        assert r.returncode == 2 and "--label: 2 names for 1 runs" in r.stderr
        r = plot(tmp_path / "e", tmp_path / "e", "--out", tmp_path / "c.png")
        assert r.returncode == 2 and "two runs named alike" in r.stderr
        before = plot(tmp_path / "e", "--out", tmp_path / "c.png").stdout
        with open(tmp_path / "e" / "metrics.csv", "a") as f:  # a running run's row, cut short as it is written
            f.write("200,800000,1.")
        r = plot(tmp_path / "e", "--out", tmp_path / "c.png")
        assert r.returncode == 0 and r.stdout == before, r.stderr
        with open(tmp_path / "e" / "metrics.csv", "a") as f:  # a whole row that is not numbers
            f.write("0,0,0,0,0,0,0.5\nx,y,z,0,0,0,0.5\n")
        r = plot(tmp_path / "e", "--out", tmp_path / "c.png")
        assert r.returncode == 1 and "e/metrics.csv: not an rl or bc metrics file" in r.stderr, r.stderr


BC_ROWS = """epoch,step,train_loss,val_loss,lr,samples_per_s,success_rate,success_at_end,mean_return,seconds
0,10,0.5,0.4,3e-4,80,,,,100
1,20,0.3,0.3,3e-4,80,0.2,,5.0,400
2,30,0.2,0.2,2e-4,80,,,,500
3,40,0.1,0.2,1e-4,80,0.5,,9.0,900
4,50,0.1,0.2,1e-5,80,0.4,,8.0,1300
"""


def test_bc_runs_plot_against_epochs_and_cannot_share_a_plot_with_dapg_runs(tmp_path):
    """dpr-train bc's metrics.csv (epoch 0-based; the table counts epochs done); a run from before `seconds` too."""
    (tmp_path / "bc").mkdir()
    (tmp_path / "bc" / "metrics.csv").write_text(BC_ROWS)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "metrics.csv").write_text("\n".join(",".join(line.split(",")[:-1])
                                                          for line in BC_ROWS.splitlines()) + "\n")
    r = plot(tmp_path / "bc", tmp_path / "old", "--out", tmp_path / "c.png", "--target", "0.5")
    assert r.returncode == 0, r.stderr
    table = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
             for line in r.stdout.splitlines() if line.startswith("| ") and "---" not in line}
    assert "epochs at best" in r.stdout
    assert table["bc"] == ["3", "50%", "4", "0.25", "4", "5", "0.36"]
    assert table["old"][:4] == ["3", "50%", "4", "-"]
    assert (tmp_path / "c.png").is_file()
    if (EXPERT / "metrics.csv").is_file():
        r = plot(EXPERT, tmp_path / "bc", "--out", tmp_path / "d.png")
        assert r.returncode == 1 and "cannot share a plot" in r.stderr and not (tmp_path / "d.png").exists()
