"""Frozen-encoder BC on cached features: the same run as computing them at every step, rebuilt when anything they
depend on changes, bad caches one line."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from dpr_models.cli import main
from dpr_models.encoders import ResNet18Encoder

from .conftest import FAST


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """Two encoder files of other weights (as two pretraining runs would give)."""
    d = tmp_path_factory.mktemp("enc")
    out = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        save_file(ResNet18Encoder().torchvision_state_dict(), str(d / f"enc{seed}.safetensors"))
        out.append(d / f"enc{seed}.safetensors")
    return out


ONE_EPOCH = [a if a != "2" or FAST[i - 1] != "--epochs" else "1" for i, a in enumerate(FAST)]


def bc(demos, out, encoder, cache, *extra, epochs: int = 1) -> int:
    return main(["bc", "--demos", str(demos), "--out", str(out), *(FAST if epochs == 2 else ONE_EPOCH),
                 "--eval-every", "0", "--encoder", str(encoder), "--encoder-mode", "frozen", "--feature-cache",
                 str(cache), *extra])


def losses(run) -> list[tuple[float, float]]:
    return [(float(r["train_loss"]), float(r["val_loss"])) for r in csv.DictReader(open(run / "metrics.csv"))]


def test_a_cached_frozen_run_is_the_run_that_computes_the_features_at_every_step(demos, weights, tmp_path, caplog):
    cache = tmp_path / "cache"
    assert bc(demos, tmp_path / "plain", weights[0], cache, "--no-cache-features", epochs=2) == 0
    assert not cache.exists()  # nothing cached when asked not to
    assert bc(demos, tmp_path / "cached", weights[0], cache, epochs=2) == 0
    files = sorted(cache.glob("*.safetensors"))
    assert len(files) == 2  # train and val
    a, b = losses(tmp_path / "plain"), losses(tmp_path / "cached")
    assert len(a) == len(b) == 2
    for (ta, va), (tb, vb) in zip(a, b):
        assert ta == pytest.approx(tb, rel=1e-4) and va == pytest.approx(vb, rel=1e-4)
    wa = load_file(str(tmp_path / "plain" / "checkpoints" / "last" / "model.safetensors"))
    wb = load_file(str(tmp_path / "cached" / "checkpoints" / "last" / "model.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-3, atol=1e-5, msg=k)
    enc = load_file(str(weights[0]))  # the frozen encoder is in the checkpoint, as loaded
    assert torch.equal(wb["encoder.body.0.weight"], enc["conv1.weight"])
    # a later run of the same (demos, encoder, transform) reads the cache: nothing new is written
    stamps = {f: f.stat().st_mtime_ns for f in files}
    caplog.set_level("INFO", logger="dpr_models.bc.features")
    assert bc(demos, tmp_path / "again", weights[0], cache, "--seed", "1") == 0
    assert {f: f.stat().st_mtime_ns for f in cache.glob("*.safetensors")} == stamps
    assert "read from the cache" in caplog.text


def test_the_cache_is_rebuilt_when_the_encoder_file_changes_and_never_for_an_augmented_stream(demos, weights, tmp_path):
    cache = tmp_path / "cache"
    enc = tmp_path / "encoder.safetensors"
    enc.write_bytes(weights[0].read_bytes())
    assert bc(demos, tmp_path / "r1", enc, cache) == 0
    first = set(cache.glob("*.safetensors"))
    enc.write_bytes(weights[1].read_bytes())  # the same path, other weights: another pretraining run's
    assert bc(demos, tmp_path / "r2", enc, cache) == 0
    second = set(cache.glob("*.safetensors"))
    assert first < second and len(second) == 4
    biggest = lambda files: max(files, key=lambda p: p.stat().st_size)  # noqa: E731  (the train split's)
    table = load_file(str(biggest(second - first)))["features"]
    old = load_file(str(biggest(first)))["features"]
    assert table.shape == old.shape and not torch.equal(table, old)
    # a shifted stream shows other pixels at every step: the encoder runs, nothing is cached
    assert bc(demos, tmp_path / "r3", weights[1], tmp_path / "cache2", "--random-shift", "2") == 0
    assert not (tmp_path / "cache2").exists()
    cfg = json.loads((tmp_path / "r3" / "config.json").read_text())
    assert cfg["random_shift"] == 2
    assert json.loads((tmp_path / "r2" / "config.json").read_text())["random_shift"] == 0  # frozen: no shift


def test_a_truncated_or_foreign_cache_is_one_line_and_left_as_it_is(demos, weights, tmp_path, capsys):
    cache = tmp_path / "cache"
    assert bc(demos, tmp_path / "r", weights[0], cache) == 0
    capsys.readouterr()
    train = max(cache.glob("*.safetensors"), key=lambda p: p.stat().st_size)
    data = train.read_bytes()
    train.write_bytes(data[: len(data) // 2])
    assert bc(demos, tmp_path / "r2", weights[0], cache) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(train) in err[0] and "truncated" in err[0] and "Traceback" not in err[0]
    assert train.read_bytes() == data[: len(data) // 2]  # not overwritten: the user decides
    assert not (tmp_path / "r2" / "checkpoints").exists()
    # a whole file under the name of another identity (copied over from another encoder's cache)
    assert bc(demos, tmp_path / "r3", weights[1], cache) == 0
    capsys.readouterr()
    other = sorted(set(cache.glob("*.safetensors")) - {train})
    sizes = {p: p.stat().st_size for p in other}
    big = max(other, key=sizes.get)
    train.write_bytes(big.read_bytes())
    assert bc(demos, tmp_path / "r4", weights[0], cache) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another dataset, encoder or image transform" in err[0]


def test_a_frozen_scratch_encoder_is_refused_unless_random_features_are_asked_for(demos, tmp_path, capsys):
    args = ["bc", "--demos", str(demos), *ONE_EPOCH, "--eval-every", "0", "--encoder-mode", "frozen",
            "--feature-cache", str(tmp_path / "cache")]
    assert main([*args, "--out", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "random weights" in err[0] and "--encoder random" in err[0]
    assert not (tmp_path / "a").exists()
    assert main([*args, "--out", str(tmp_path / "b"), "--encoder", "random"]) == 0
    assert len(list((tmp_path / "cache").glob("*.safetensors"))) == 2
