"""Precision is never silent: half-precision banks and autocast are refused with what to do, and
every fallback from the engine warns once with its reason."""

from __future__ import annotations

import warnings

import pytest
import torch

import batchfield as bf
from batchfield.nn import StackedMLP


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_banks_are_refused_with_what_to_do(dtype):
    with pytest.raises(ValueError, match=rf"{dtype} banks are not supported.*torch.float32"):
        bf.ModelBank(lambda: StackedMLP(3, 8, 2, 1), dtype=dtype)
    bank = bf.ModelBank(lambda: StackedMLP(3, 8, 2, 1), seed=0)
    bank.add(2)
    before = {k: v.detach().clone() for k, v in bank.leaves.items()}
    with pytest.raises(ValueError, match=r"ModelBank.to\(dtype=...\).*not supported"):
        bank.to(dtype=dtype)
    assert bank.dtype == torch.float32  # nothing changed
    assert all(torch.equal(before[k], v) for k, v in bank.leaves.items())
    with pytest.raises(ValueError, match=r"parameter 'w' is .*master weights"):
        bf.optim.BatchedAdamW({"w": torch.zeros(2, 3, dtype=dtype, requires_grad=True)})


@pytest.mark.parametrize("packed", [False, True])
def test_autocast_is_refused_not_half_honoured(packed):
    bank = bf.ModelBank(lambda: StackedMLP(3, 8, 2, 1), seed=0)
    bank.add(2)
    x = torch.rand(2, 5, 3)
    call = (
        (lambda: bank(x.reshape(10, 3), model_ids=torch.arange(10) % 2))
        if packed
        else (lambda: bank(x))
    )
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with pytest.raises(RuntimeError, match=r"inside torch.autocast\('cpu'\).*enabled=False"):
            call()
        with torch.autocast("cpu", enabled=False):
            out = call()
    assert out.dtype == torch.float32


def test_a_layer_path_fallback_warns_once_with_its_reason(monkeypatch):
    if bf.fused.fused_kernel() is None:
        pytest.skip("the engine is not built")
    monkeypatch.setattr(bf.engine, "_said", set())
    bank = bf.ModelBank(lambda: StackedMLP(3, 8, 2, 1, activation="tanh"), seed=0)
    bank.add(2)
    with pytest.warns(bf.engine.EngineFallbackWarning, match="StackedMLP runs on the layer path"):
        bank(torch.rand(2, 5, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bank(torch.rand(2, 5, 3))  # once per kind and reason
    with pytest.warns(bf.engine.EngineFallbackWarning, match="StackedMLP pads packed points"):
        bank(torch.rand(6, 3), model_ids=torch.tensor([0, 1, 1, 0, 1, 1]))
