"""dpr_models/runs.py: the run folder every trainer keeps (config.json, metrics.csv, tb/, the resume guard)."""

from __future__ import annotations

import csv
import json

import pytest

from dpr_models.runs import RunFolder

COLUMNS = ("step", "loss", "lr")


def rows(run: RunFolder) -> list[dict]:
    with open(run.out / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_resume_keeps_the_checkpointed_rows_and_appends_after_them(tmp_path):
    run = RunFolder(tmp_path / "run", "pretrain", COLUMNS, "pretrain")
    run.open_log()
    for step in range(1, 6):
        run.log({"step": step, "loss": 1.0 / step, "lr": None}, step, "step")  # None: an empty cell
    # not closed: as a killed run leaves it; every row is on disk already
    assert [r["step"] for r in rows(run)] == ["1", "2", "3", "4", "5"] and rows(run)[0]["lr"] == ""
    again = RunFolder(tmp_path / "run", "pretrain", COLUMNS, "pretrain")
    kept = again.open_log(lambda r: int(r["step"]) <= 3)  # the checkpoint is at step 3: steps 4-5 are redone
    assert [r["step"] for r in kept] == ["1", "2", "3"]
    again.log({"step": 4, "loss": 0.3, "lr": 0.1, "unknown": 7}, 4, "step")  # a key outside the columns: not a column
    again.close()
    assert [(r["step"], r["lr"]) for r in rows(again)] == [("1", ""), ("2", ""), ("3", ""), ("4", "0.1")]
    assert list(rows(again)[0]) == list(COLUMNS)
    assert not (tmp_path / "run" / ".metrics.csv.tmp").exists() and any((tmp_path / "run" / "tb").iterdir())


def test_a_fresh_start_rewrites_metrics_and_keeps_no_rows(tmp_path):
    run = RunFolder(tmp_path / "run", "bc", ("epoch", "loss"), "bc")
    run.open_log()
    run.log({"epoch": 0, "loss": 2.0}, 0, "epoch")
    run.close()
    run.open_log(None)
    run.close()
    assert rows(run) == []


def test_the_guard_refuses_each_wrong_start_in_one_line(tmp_path):
    out = tmp_path / "run"
    run = RunFolder(out, "bc", COLUMNS, "bc")
    with pytest.raises(ValueError, match=r"checkpoints/last: no checkpoint to resume from"):
        run.guard(resume=True)
    run.guard(resume=False)  # nothing there: a fresh start
    (out / "checkpoints" / "00001").mkdir(parents=True)
    (out / "checkpoints" / "last").symlink_to("00001")
    with pytest.raises(ValueError, match=r"holds checkpoints; pass --resume"):
        run.guard(resume=False)
    run.guard(resume=True)
    run.write_config({"method": "dpr", "data": "shards"})  # what a pretraining run writes
    with pytest.raises(ValueError, match=r"holds a dpr-train pretrain run, not a dpr-train bc run"):
        run.guard(resume=True)
    assert json.loads((out / "config.json").read_text()) == {"method": "dpr", "data": "shards"}
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=r"exists and is not a folder"):
        RunFolder(tmp_path / "file", "bc", COLUMNS, "bc").guard(resume=False)
