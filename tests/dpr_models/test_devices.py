"""dpr_models.devices: whether a CPU computes bf16, and the warning where autocast would emulate it."""

from __future__ import annotations

import logging

import pytest
import torch

from dpr_models import devices


def _raise():
    raise RuntimeError("cpuinfo failed")


@pytest.mark.parametrize(("machine", "avx512_bf16", "amx", "expected"), [
    ("x86_64", False, False, False),      # AVX2 only: emulated
    ("x86_64", True, False, True),
    ("x86_64", False, True, True),
    ("x86_64", None, False, False),       # one check missing, the other says no
    ("x86_64", None, None, True),         # torch cannot say
    ("x86_64", _raise, _raise, True),
    ("aarch64", False, False, True),      # these checks are x86's: not a verdict on ARM
])
def test_cpu_computes_bf16(monkeypatch, machine, avx512_bf16, amx, expected):
    monkeypatch.setattr(devices.platform, "machine", lambda: machine)
    for name, v in (("_is_avx512_bf16_supported", avx512_bf16), ("_is_amx_tile_supported", amx)):
        if v is None:
            monkeypatch.delattr(torch.cpu, name, raising=False)
        else:
            monkeypatch.setattr(torch.cpu, name, v if callable(v) else (lambda v=v: v), raising=False)
    assert devices.cpu_computes_bf16() is expected


def test_bf16_autocast_warns_only_where_it_would_be_emulated(monkeypatch, caplog):
    cpu = torch.device("cpu")
    monkeypatch.setattr(devices, "cpu_computes_bf16", lambda: False)
    with caplog.at_level(logging.WARNING, logger="dpr_models.devices"):
        with devices.bf16_autocast(cpu, True):
            assert torch.get_autocast_dtype("cpu") == torch.bfloat16 and torch.is_autocast_enabled("cpu")
        assert caplog.text.count("pass --no-bf16") == 1
        caplog.clear()
        devices.bf16_autocast(cpu, False)
        devices.bf16_autocast(cpu, True, warn=False)
        monkeypatch.setattr(devices, "cpu_computes_bf16", lambda: True)
        devices.bf16_autocast(cpu, True)
        assert caplog.text == ""


def test_torch_threads_sets_the_count_inside_and_gives_the_callers_back_even_on_an_error():
    torch_threads = devices.torch_threads
    outside = torch.get_num_threads()
    torch.set_num_threads(2)  # so that setting 1 inside changes something, on any machine
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("a failed evaluation")
    assert torch.get_num_threads() == before
    with torch_threads(None):  # a GPU evaluation: left as it is
        assert torch.get_num_threads() == before
    torch.set_num_threads(outside)
