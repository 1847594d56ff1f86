"""The pretraining loop end to end on real shards: resume, checkpoints, resolution switch, methods."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch

from dpr_models.encoders import resnet18_encoder
from dpr_models.pretrain.config import PretrainConfig
from dpr_models.pretrain.train import train


@pytest.fixture(scope="module")
def shards(shards_skip2):
    return shards_skip2  # 10 train frames, shared (tests/conftest.py)


def cfg(data, out, **kw):
    # float32: on a CPU without bf16 arithmetic autocast is emulated (25x slower on an AVX2 one); one test keeps bf16
    base = dict(batch_size=4, epochs=4, low_resolution=64, high_resolution=96, switch_fraction=0.5, num_workers=0,
                checkpoint_every=2, progress=False, bf16=False)
    return PretrainConfig(data=data, out=out, **{**base, **kw})


def metrics(run: Path) -> list[dict]:
    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_resume_continues_the_same_loss_curve_and_resolution_switches(shards, tmp_path):
    train(cfg(shards, tmp_path / "a"))
    full = metrics(tmp_path / "a")
    assert len(full) == 8  # 10 frames, batches of 4: 2 per epoch, 4 epochs
    assert [int(r["resolution"]) for r in full] == [64] * 4 + [96] * 4  # switch after 50% of the epochs
    train(cfg(shards, tmp_path / "b", max_steps=3))
    train(cfg(shards, tmp_path / "b", resume=True))
    resumed = metrics(tmp_path / "b")
    assert [r["step"] for r in resumed] == [r["step"] for r in full]
    for a, b in zip(full, resumed):
        assert float(a["loss"]) == pytest.approx(float(b["loss"]), abs=1e-6)
    assert (tmp_path / "b" / "checkpoints" / "last").resolve().name == "00000008"


def test_the_encoder_checkpoint_round_trips(shards, tmp_path):
    from safetensors.torch import load_file

    from dpr_models.pretrain.model import PretrainModel

    train(cfg(shards, tmp_path / "r", max_steps=2, method="pixcontrast"))
    ck = tmp_path / "r" / "checkpoints" / "last"
    enc = resnet18_encoder(weights=ck / "encoder.safetensors").eval()
    model = PretrainModel("pixcontrast")
    model.load_state_dict(load_file(str(ck / "model.safetensors")))
    x = torch.randn(2, 3, 64, 64)
    torch.testing.assert_close(enc(x), model.encoder.eval()(x), rtol=0, atol=0)


def test_instance_method_under_bf16_and_refusing_to_overwrite(shards, tmp_path, caplog):
    from dpr_models.devices import cpu_computes_bf16

    with caplog.at_level("WARNING", logger="dpr_models.devices"):
        row = train(cfg(shards, tmp_path / "i", max_steps=1, method="instance", bf16=True))
    assert math.isfinite(row["loss"])
    assert ("pass --no-bf16" in caplog.text) == (not cpu_computes_bf16())  # an emulated bf16 is named
    assert "loss_pix" not in row and row["loss"] == row["loss_ins"]
    with pytest.raises(ValueError, match="pass --resume"):
        train(cfg(shards, tmp_path / "i", max_steps=1, method="instance", checkpoint_every=1))


@pytest.mark.parametrize("augment", ["device", "device-decode"])
def test_every_augment_mode_trains_from_the_same_draws(shards, tmp_path, augment):
    """The same seed gives the same first-step loss whichever side makes the views (up to resampling and
    uint8 rounding), and every mode trains on."""
    ref = train(cfg(shards, tmp_path / "loader", max_steps=2, bf16=False))
    got = train(cfg(shards, tmp_path / augment, max_steps=2, bf16=False, augment=augment))
    assert got["step"] == 2 and got["loss"] == pytest.approx(ref["loss"], rel=0.05)
    assert (tmp_path / augment / "config.json").read_text().count(f'"augment": "{augment}"') == 1


def test_resume_after_a_kill_logs_each_step_once_and_refuses_changed_options(shards, tmp_path):
    import shutil

    from dpr_models.checkpoint import link

    run = tmp_path / "k"
    train(cfg(shards, run, max_steps=3, keep_checkpoints=0))  # checkpoints at 2 and 3 (the end)
    ckpts = run / "checkpoints"
    shutil.rmtree(ckpts / "00000003")  # as if killed after step 3 was logged, before its checkpoint
    link(ckpts, "last", "00000002")
    with pytest.raises(ValueError, match=r"--epochs 5 \(the run has 4\)"):
        train(cfg(shards, run, epochs=5, resume=True))
    train(cfg(shards, run, resume=True, keep_checkpoints=1))
    steps = [int(r["step"]) for r in metrics(run)]
    assert steps == list(range(1, 9))
    assert sorted(p.name for p in ckpts.iterdir()) == ["00000008", "last"]
    assert all(0 <= float(r["depth_pruned_fraction"]) <= 1 for r in metrics(run))


def test_bad_options_are_one_line_errors(tmp_path):
    from dpr_models.cli import main

    base = ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "r")]
    for argv in (["--tau", "0"], ["--max-steps", "-1"], ["--warmup-fraction", "5"], ["--momentum-start", "2"]):
        with pytest.raises(SystemExit) as e:  # refused while parsing: tyro's one boxed message, exit 2
            main([*base, *argv])
        assert e.value.code == 2
    assert main([*base, "--device", "bogus"]) == 1
    if not torch.cuda.is_available():
        assert main([*base, "--device", "cuda"]) == 1
    assert not (tmp_path / "r").exists()


def test_resume_from_another_working_directory_with_a_relative_path(shards, tmp_path, monkeypatch):
    import shutil

    train(cfg(shards, tmp_path / "r", max_steps=2))
    monkeypatch.chdir(shards.parent)
    train(cfg(Path(shards.name), tmp_path / "r", resume=True, max_steps=4))  # the same folder, spelt relatively
    assert [int(r["step"]) for r in metrics(tmp_path / "r")] == [1, 2, 3, 4]
    other = tmp_path / "copy"
    shutil.copytree(shards, other)
    with pytest.raises(ValueError, match=r"--data .*copy \(the run has .*shards\)"):
        train(cfg(other, tmp_path / "r", resume=True))


@pytest.mark.parametrize("method", ["moco", "pixpro", "pri3d"])
def test_baselines_train_resume_exactly_and_export_torchvision_weights(method, shards, tmp_path):
    """MoCo v2 (its queue is saved and resumed with the model), PixPro and Pri3D (on frame pairs): a run stopped
    after a step and resumed logs the uninterrupted run's losses; the encoder loads into torchvision's resnet18
    with only fc.* missing."""
    import torchvision
    from safetensors.torch import load_file

    kw = dict(method=method, queue_size=16, bf16=False, max_steps=2)
    full = train(cfg(shards, tmp_path / "full", **kw))
    train(cfg(shards, tmp_path / "part", **{**kw, "max_steps": 1}))
    train(cfg(shards, tmp_path / "part", **kw, resume=True))
    assert [r["loss"] for r in metrics(tmp_path / "part")] == [r["loss"] for r in metrics(tmp_path / "full")]
    assert full["loss"] == pytest.approx(float(metrics(tmp_path / "part")[-1]["loss"]))
    ck = tmp_path / "full" / "checkpoints" / "last"
    state = load_file(str(ck / "model.safetensors"))
    if method == "moco":
        assert state["queue.keys"].shape == (16, 128) and int(state["queue.ptr"]) == (2 * 4) % 16
        assert "predictor.0.weight" not in state and "propagation.transform.weight" not in state
    elif method == "pri3d":
        assert not any(k.startswith("momentum_") for k in state) and "pixel_projector.0.weight" in state
        assert 0 < float(metrics(tmp_path / "full")[0]["positive_fraction"]) < 1  # share of view-1 cells matched
    else:
        assert "propagation.transform.weight" in state and "momentum_pixel_projector.0.weight" in state
    net = torchvision.models.resnet18()
    missing, unexpected = net.load_state_dict(load_file(str(ck / "encoder.safetensors")), strict=False)
    assert sorted(missing) == ["fc.bias", "fc.weight"] and not unexpected


def test_an_unknown_method_lists_the_choices(tmp_path, capsys):
    from dpr_models.cli import main

    with pytest.raises(SystemExit) as e:
        main(["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--method", "simclr"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert all(m in err for m in ("dpr", "pixcontrast", "pixpro", "moco", "pri3d", "instance")), err


def test_pri3d_without_frame_pairs_is_one_line(shards, tmp_path, capsys):
    from dpr_models.cli import main

    args = ["pretrain", "--data", str(shards), "--out", str(tmp_path / "r"), "--method", "pri3d", "--batch-size", "2",
            "--num-workers", "0", "--no-progress"]
    assert main([*args, "--pri3d-overlap", "0.001", "0.01"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no frame pair overlapping by 0%-1%" in err[0] and "scene0000_00" in err[0], err
    with pytest.raises(SystemExit) as e:  # refused while parsing, as every option that cannot be
        main([*args, "--augment", "device"])
    assert e.value.code == 2 and "--augment loader" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_resume_over_data_rebuilt_under_the_run_is_refused(shards, tmp_path):
    """The data's fingerprint (every shard's hash) is in each checkpoint: a rebuilt --data would change the
    schedule and the samples already seen, so the resume is refused by name; the same data resumes."""
    import shutil

    data = shutil.copytree(shards, tmp_path / "data")
    run = tmp_path / "r"
    train(cfg(data, run, max_steps=2))
    m = json.loads((data / "manifest.json").read_text())
    saved = json.dumps(m)
    m["splits"]["train"]["shards"][0]["sha256"] = "f" * 64  # as a rebuild with other content would record
    (data / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match=r"--resume over other data: .* holds another build"):
        train(cfg(data, run, max_steps=3, resume=True))
    (data / "manifest.json").write_text(saved)
    train(cfg(data, run, max_steps=3, resume=True))
    assert [int(r["step"]) for r in metrics(run)] == [1, 2, 3]


def _save_rng(d, cpu):
    from safetensors.torch import save_file

    save_file({"cpu": cpu}, str(d / "rng.safetensors"))


@pytest.mark.parametrize("damage,says", [
    (lambda d: (d / "optimizer.safetensors").write_bytes((d / "optimizer.safetensors").read_bytes()[:100]),
     "optimizer.safetensors: damaged checkpoint"),
    (lambda d: (d / "model.safetensors").unlink(), "model.safetensors: damaged checkpoint"),
    (lambda d: (d / "state.json").write_text("[1, 2]"), "state.json: damaged checkpoint (it holds no step, loader)"),
    (lambda d: (d / "state.json").write_text('{"step": "2", "loader": {}}'), "its step or epoch is not a whole number"),
    (lambda d: (d / "state.json").write_text('{"step": 2'), "state.json: damaged checkpoint"),
    (lambda d: (d / "state.json").write_text('{"step": 2, "loader": {}}'),
     "state.json: loader state: not a loader's"),
    (lambda d: (d / "state.json").write_text('{"step": 2, "loader": {"epoch": 0, "batches_done": 2}, "data": null}'),
     "state.json: damaged checkpoint (its data is not what a run saves)"),
    (lambda d: (d / "config.json").write_text('{"method": "dp'), "config.json: damaged checkpoint"),
    (lambda d: _save_rng(d, torch.zeros(7, dtype=torch.uint8)), "rng.safetensors: damaged checkpoint"),
])
def test_resume_from_a_damaged_checkpoint_is_one_line_naming_the_file(shards, tmp_path, capsys, damage, says):
    from dpr_models.cli import main

    run = tmp_path / "r"
    args = ["pretrain", "--data", str(shards), "--out", str(run), "--batch-size", "4", "--epochs", "4",
            "--low-resolution", "64", "--high-resolution", "96", "--num-workers", "0", "--no-progress", "--no-bf16",
            "--max-steps", "2", "--checkpoint-every", "2"]
    assert main(args) == 0
    damage((run / "checkpoints" / "last").resolve())
    capsys.readouterr()
    assert main([*args, "--resume"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and "Traceback" not in err[0], err


def test_an_out_holding_another_kind_of_run_is_refused(shards, tmp_path):
    import json

    from dpr_models.cli import main

    other = tmp_path / "rl"
    (other / "checkpoints" / "last").mkdir(parents=True)
    (other / "config.json").write_text(json.dumps({"kind": "dpr-rl-expert", "task": "PickCube-v1"}))
    for resume in (False, True):
        with pytest.raises(ValueError, match="holds a dpr-train rl run, not a dpr-train pretrain run"):
            train(cfg(shards, other, max_steps=1, resume=resume))
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match="afile: exists and is not a folder; choose another --out"):
        train(cfg(shards, tmp_path / "afile", max_steps=1))
    assert main(["eval", "--policy", str(tmp_path / "p")]) == 1  # nothing there yet
    train(cfg(shards, tmp_path / "p", max_steps=1))
    with pytest.raises(ValueError, match="a dpr-train pretrain checkpoint; dpr-train eval acts with"):
        from dpr_models.bc.evaluate import resolve_checkpoint

        resolve_checkpoint(tmp_path / "p")


def test_resuming_a_finished_run_says_there_is_nothing_to_do(shards, tmp_path, capsys):
    from dpr_models.cli import main

    args = ["pretrain", "--data", str(shards), "--out", str(tmp_path / "r"), "--batch-size", "4", "--epochs", "4",
            "--low-resolution", "64", "--high-resolution", "96", "--num-workers", "0", "--no-progress", "--no-bf16",
            "--max-steps", "1"]
    assert main(args) == 0
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "already trained to step 1; nothing to do" in out and "nan" not in out, out


def test_a_run_from_before_the_color_option_keeps_the_hsv_steps_over_every_resume(shards, tmp_path):
    run = tmp_path / "old"
    train(cfg(shards, run, max_steps=2))
    for f in {p.resolve() for p in [run / "config.json", *(run / "checkpoints").glob("*/config.json")]}:  # as saved
        # before the option (last is a link to one of them)
        options = json.loads(f.read_text())
        options.pop("color")
        f.write_text(json.dumps(options))
    train(cfg(shards, run, max_steps=3, resume=True))  # goes on with hsv, and says so in its options now
    assert json.loads((run / "checkpoints" / "last" / "config.json").read_text())["color"] == "hsv"
    with pytest.raises(ValueError, match=r"--color twist \(the run has hsv\)"):
        train(cfg(shards, run, max_steps=4, resume=True))
    train(cfg(shards, run, max_steps=4, resume=True, color="hsv"))


def test_a_run_from_before_the_color_option_resumes_with_the_hsv_steps_it_used(shards, tmp_path):
    from dpr_models.pretrain.train import run_color

    ckpts = tmp_path / "run" / "checkpoints"
    (ckpts / "last").mkdir(parents=True)
    saved = cfg(shards, tmp_path / "run").to_json()
    for options, resume, color, want in [({k: v for k, v in saved.items() if k != "color"}, True, "twist", "hsv"),
                                         (saved, True, "twist", "twist"), ({**saved, "color": "hsv"}, True, "hsv", "hsv"),
                                         ({}, False, "twist", "twist"), ({}, False, "hsv", "hsv")]:
        (ckpts / "last" / "config.json").write_text(json.dumps(options))
        assert run_color(cfg(shards, tmp_path / "run", resume=resume, color=color), ckpts) == want
