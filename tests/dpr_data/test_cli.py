"""The `dpr-data` command as users run it: exit codes, one-line errors, no tracebacks."""

from __future__ import annotations

import subprocess
import sys


def dpr_data(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "dpr_data.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def _one_line_error(r, *needles):
    assert r.returncode != 0
    assert "Traceback" not in r.stderr, r.stderr
    lines = [l for l in r.stderr.splitlines() if l.startswith("dpr-data: error:")]
    assert lines, r.stderr
    for n in needles:
        assert any(n in l for l in lines), (n, r.stderr)
    return lines


def test_help_lists_the_subcommands():
    r = dpr_data("--help")
    assert r.returncode == 0
    for cmd in ("make-sample", "build-scannet", "verify", "inspect"):
        assert cmd in r.stdout


def test_verify_of_a_folder_without_manifest(tmp_path):
    _one_line_error(dpr_data("verify", tmp_path), f"{tmp_path}/manifest.json: missing")


def test_bad_option_value_is_one_line(tmp_path):
    _one_line_error(dpr_data("build-scannet", tmp_path, tmp_path / "o", "--size", "big"), "--size must be WIDTHxHEIGHT")


def test_missing_source(tmp_path):
    _one_line_error(dpr_data("build-scannet", tmp_path / "nope", tmp_path / "o"), "source folder does not exist")


def test_a_bad_scene_fails_the_exit_code_but_not_the_build(source_copy, tmp_path):
    sens = source_copy / "scans" / "scene0011_00" / "scene0011_00.sens"
    sens.write_bytes(sens.read_bytes()[:5000])
    out = tmp_path / "o"
    r = dpr_data("build-scannet", source_copy, out, "--frame-skip", "5", "--no-progress")
    lines = _one_line_error(r, "scene0011_00.sens: truncated at frame 0")
    assert len(lines) == 1
    assert "train 4 samples" in r.stdout
    assert dpr_data("verify", out).returncode == 0
    inspect = dpr_data("inspect", out)
    assert inspect.returncode == 0 and "error scene0011_00" in inspect.stdout


def test_verify_reports_the_damaged_shard(sample_source, tmp_path):
    out = tmp_path / "o"
    assert dpr_data("build-scannet", sample_source, out, "--frame-skip", "5", "--no-progress").returncode == 0
    shard = out / "train" / "scannet-train-000000.tar"
    data = bytearray(shard.read_bytes())
    data[700] ^= 0x10  # inside the first member's data
    shard.write_bytes(bytes(data))
    _one_line_error(dpr_data("verify", out), "scannet-train-000000.tar: sha256 differs")


def test_the_cli_starts_without_torch():
    """`dpr-data` starts in a fraction of a second: no torch, torchvision or simulator at start-up."""
    code = ("import sys, dpr_data.cli; print(sorted(m for m in ('torch', 'torchvision', 'mani_skill', 'ray') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


def test_inspect_refuses_a_preview_that_cannot_be_an_image_before_printing(shards_skip2, tmp_path, capsys):
    from dpr_data.cli import main

    (tmp_path / "afile").write_text("x")
    for bad, says in [(tmp_path / "sheet.txt", "name an image file"), (tmp_path / "afile" / "s.png", "is a file, not a folder"),
                      (tmp_path, "name an image file")]:
        assert main(["inspect", str(shards_skip2), "--preview", str(bad)]) == 1
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and says in err, err
    assert main(["inspect", str(shards_skip2), "--preview", str(tmp_path / "new" / "sheet.jpg")]) == 0
    assert (tmp_path / "new" / "sheet.jpg").read_bytes()[:2] == b"\xff\xd8"  # written as the suffix says
