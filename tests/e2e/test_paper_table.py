"""pipelines/recipes/paper_table.py end to end on demos converted from ManiSkill's own file (its images at 64 px;
scratch: no ScanNet)."""

from __future__ import annotations

import csv

from tests.conftest import script


def test_grid_runs_tabulates_plots_and_resumes(ms3_demos_64, tmp_path, capsys):
    GridConfig, main = (getattr(script("pipelines/recipes/paper_table.py"), n) for n in ("GridConfig", "main"))

    cfg = GridConfig(out=tmp_path / "grid", methods=("scratch", "supervised"), demos=ms3_demos_64.parent,
                     bc_args="--epochs 2 --eval-every 1 --episodes 1 --max-episode-steps 3 --no-progress --save-videos 0")
    assert main(cfg) == 0
    out = capsys.readouterr().out
    assert "$ dpr-train bc --demos" in out and "skipping supervised (no --supervised-weights file)" in out
    rows = list(csv.DictReader(open(tmp_path / "grid" / "results.csv")))
    assert [(r["task"], r["method"], r["proprio"], r["seed"]) for r in rows] == [("PickCube-v1", "scratch", "inject", "0")]
    assert 0.0 <= float(rows[0]["success_rate"]) <= 1.0 and rows[0]["episodes"] == "1"
    table = (tmp_path / "grid" / "table.md").read_text()
    assert "| Scratch | inject |" in table and "PickCube-v1 (paper)" in table
    assert next(ln for ln in table.splitlines() if ln.startswith("| Scratch | inject |")).rstrip().endswith("| 45.0 |")
    png = tmp_path / "grid" / "plots" / "PickCube-v1.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a rerun finds every run finished: no training command, the same results
    assert main(cfg) == 0
    assert "$ dpr-train bc" not in capsys.readouterr().out
    assert list(csv.DictReader(open(tmp_path / "grid" / "results.csv"))) == rows


def test_the_papers_numbers_stand_beside_ours():
    t = script("pipelines/recipes/paper_table.py")
    PAPER_TABLE_I, PAPER_TASKS, paper_number = t.PAPER_TABLE_I, t.PAPER_TASKS, t.paper_number

    assert set(PAPER_TASKS) == {"PickCube", "StackCube", "PickSingleYCB", "Fill", "Hang", "Excavate"}
    assert all(len(v) == 6 for v in PAPER_TABLE_I.values())
    assert paper_number("dpr", "PickCube-v1", "inject") == 94.4 and paper_number("pixpro", "PickCube-v1", "inject") == 9.4
    assert paper_number("scratch", "Excavate-v0", "inject") == 20.1 and paper_number("rgbd", "StackCube-v1", "inject") == 90.1
    assert paper_number("dpr", "Fill-v0", "none") == 64.0 and paper_number("pri3d", "Fill-v0", "inject") == 57.4
    assert paper_number("dpr", "PickCube-v1", "none") is None and paper_number("dpr", "NoSuch-v1", "inject") is None


def test_soft_body_tasks_come_from_ms2_files_and_are_trained_not_evaluated(tmp_path, capsys):
    import pytest
    GridConfig, main = (getattr(script("pipelines/recipes/paper_table.py"), n) for n in ("GridConfig", "main"))

    from tests.dpr_data.maniskill.test_convert import MS2, _soft_body

    if not MS2.exists():
        pytest.skip(f"fixture missing: {MS2}")
    ms2 = tmp_path / "ms2"
    _soft_body(ms2, "Fill-v0", lambda g: g[:, :2])  # Hang-v0 has no file: skipped, said
    cfg = GridConfig(out=tmp_path / "grid", tasks=("Fill-v0", "Hang-v0"), methods=("scratch",), ms2_dir=ms2,
                     demos=tmp_path / "demos", bc_args="--epochs 1 --batch-size 8 --num-workers 0 --no-progress")
    assert main(cfg) == 0
    out = capsys.readouterr().out
    assert "$ dpr-data convert-demos" in out and "skipping Hang-v0 (no ManiSkill 2 file for it: --ms2-dir)" in out
    assert "--eval-every 0" in next(ln for ln in out.splitlines() if ln.startswith("$ dpr-train bc"))
    row = next(ln for ln in (tmp_path / "grid" / "table.md").read_text().splitlines() if ln.startswith("| Scratch"))
    assert row.rstrip().endswith("| trained, not evaluated | 42.5 |"), row
