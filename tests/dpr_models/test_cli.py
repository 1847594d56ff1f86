"""`dpr-train` as users run it."""

import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "dpr_models.cli", *map(str, args)], capture_output=True, text=True)


def test_help_and_one_line_errors(tmp_path):
    r = run("pretrain", "--help")
    assert r.returncode == 0 and "--method" in r.stdout and "--switch-fraction" in r.stdout
    r = run("pretrain", "--data", tmp_path / "nope", "--out", tmp_path / "run", "--no-progress")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("dpr-train: error:") and "manifest.json: missing" in r.stderr
    assert run().returncode == 2


def test_every_subcommand_has_help_and_bad_paths_are_one_line(tmp_path):
    for sub, flag in (("bc", "--encoder-lr-mult"), ("eval", "--save-videos"), ("gradcam", "--num-frames")):
        r = run(sub, "--help")
        assert r.returncode == 0 and flag in r.stdout, sub
    for args in (("bc", "--demos", tmp_path / "none", "--out", tmp_path / "r", "--no-progress"),
                 ("eval", "--policy", tmp_path / "none"),
                 ("gradcam", "--encoder", tmp_path / "none.safetensors", "--data", tmp_path, "--out", tmp_path / "g")):
        r = run(*args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 1 and "Traceback" not in r.stderr and len(lines) == 1, (args, r.stderr)
        assert lines[0].startswith("dpr-train: error:") and "none" in lines[0]


def test_the_wrong_kind_of_build_is_one_line_before_anything_is_created(sample_source, ms3_demos, tmp_path, capsys):
    """Each trainer is handed the other kind of build: one line naming the folder and what it holds; no run folder."""
    from safetensors.torch import save_file

    from dpr_data.scannet.build import build_scannet
    from dpr_data.scannet.config import BuildScanNetConfig
    from dpr_models.cli import main
    from dpr_models.encoders import resnet18_encoder

    scannet = tmp_path / "scannet"
    build_scannet(BuildScanNetConfig(source=sample_source, out=scannet, progress=False))
    encoder = tmp_path / "encoder.safetensors"
    save_file(resnet18_encoder().state_dict(), str(encoder))
    for args, holds in [
        (("pretrain", "--data", ms3_demos, "--method", "dpr"), "holds ManiSkill demos"),
        (("pretrain", "--data", ms3_demos, "--method", "instance"), "holds ManiSkill demos"),
        (("bc", "--demos", scannet), "holds ScanNet shards"),
        (("dapg", "--demos", scannet, "--task", "PickCube-v1"), "holds ScanNet shards"),
        (("gradcam", "--data", ms3_demos, "--encoder", encoder), "holds ManiSkill demos"),
    ]:
        out = tmp_path / f"run-{args[0]}"
        rc = main([*map(str, args), "--out", str(out), *(() if args[0] == "gradcam" else ("--no-progress",))])
        lines = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(lines) == 1, (args, lines)
        assert holds in lines[0] and str(args[2]) in lines[0] and not out.exists(), (args, lines)


def test_the_cli_starts_without_torch():
    """`dpr-train --help` and the parsing of every subcommand's options need no torch, torchvision or simulator:
    each subcommand imports what it runs."""
    import subprocess
    import sys

    code = ("import sys, dpr_models.cli; print(sorted(m for m in ('torch', 'torchvision', 'mani_skill', 'ray') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"
