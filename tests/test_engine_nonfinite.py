"""NaN and inf propagate through the engine exactly as through the layer path (torch), forward
and backward, so that ``ModelBank.step``'s non-finite guard sees them.

A ReLU written ``max(x, 0)`` turns NaN into 0: a slot with a NaN weight then gave finite outputs
and was stepped. Every engine path (each micro-kernel, the ``at::mm`` products, packed calls) must
give the NaN / inf pattern torch gives, and a poisoned slot must be skipped, the others stepped.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchfield as bf
from batchfield.encoding import FrequencyEncoding
from batchfield.fused import OccupancyColourField, fused_kernel
from batchfield.nn import Chain, StackedMLP

pytestmark = pytest.mark.skipif(fused_kernel() is None, reason="the engine is not built")

FIELDS = {
    "mlp": (lambda: StackedMLP(3, 16, 3, 2, skip_layers=(1,)), "layers.1.weight"),
    "chain": (lambda: Chain(FrequencyEncoding(3), StackedMLP(21, 16, 2, 1)), "1.layers.0.bias"),
    "vmap field": (lambda: OccupancyColourField(8, 3), "decoder.trunk.layers.1.weight"),
}


def _outputs(out):
    return out if isinstance(out, tuple) else (out,)


def _same_nonfinite(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    assert torch.equal(torch.isnan(a), torch.isnan(b)), f"{what}: NaN where torch has none, or not"
    assert torch.equal(torch.isposinf(a), torch.isposinf(b)), f"{what}: +inf differs"
    assert torch.equal(torch.isneginf(a), torch.isneginf(b)), f"{what}: -inf differs"
    finite = torch.isfinite(b)
    torch.testing.assert_close(a[finite], b[finite], atol=1e-4, rtol=1e-4, msg=what)


@settings(max_examples=30, deadline=None)
@given(
    field=st.sampled_from(sorted(FIELDS)),
    poison=st.sampled_from([math.nan, math.inf, -math.inf]),
    where=st.sampled_from(["weight", "input"]),
    packed=st.booleans(),
    own_gemm=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_nonfinite_values_propagate_as_in_torch(field, poison, where, packed, own_gemm, seed):
    factory, name = FIELDS[field]
    kernel = fused_kernel()
    g = torch.Generator().manual_seed(seed)
    bank = bf.ModelBank(factory, capacity=3, seed=seed % 997)
    bank.add(3)
    x = torch.rand(3, 12, 3, generator=g) * 2 - 1
    if where == "weight":
        with torch.no_grad():
            w = bank.leaves[name]
            w[1].view(-1)[int(torch.randint(0, w[1].numel(), (1,), generator=g))] = poison
    else:
        x[1, int(torch.randint(0, 12, (1,), generator=g)), 0] = poison
    kernel.set_own_gemm(own_gemm)
    try:
        if packed:
            ids = torch.arange(3).repeat_interleave(12)
            outs = _outputs(bank(x.reshape(-1, 3), model_ids=ids))
            outs = tuple(o.reshape(3, 12, -1) for o in outs)
        else:
            outs = _outputs(bank(x))
        modules = [bank.export(k) for k in range(3)]  # the weights before the step
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sum(o.sum() for o in outs).backward()
            stepped = bank.step()
    finally:
        kernel.set_own_gemm(True)
    refs = [_outputs(modules[k](x[k])) for k in range(3)]
    for j, o in enumerate(outs):
        for k in range(3):
            _same_nonfinite(o[k].detach(), refs[k][j].detach(), f"{field} output {j}, slot {k}")
    # the poisoned slot is skipped exactly when torch's gradient would not be finite
    module = modules[1]
    sum(o.sum() for o in refs[1]).backward()
    torch_bad = any(
        not bool(torch.isfinite(p.grad).all()) for p in module.parameters() if p.grad is not None
    )
    assert (1 in bank.last_skipped) == torch_bad, (bank.last_skipped, torch_bad)
    assert set(stepped) | set(bank.last_skipped) == {0, 1, 2}
