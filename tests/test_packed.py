"""Packed evaluation, ``bank(x, model_ids=ids)``, against a loop over plain per-model modules.

Random point counts (zeros included), random order, both dtypes, every stacked field kind (an MLP
in pieces, a Chain of an engine encoding and an MLP with per-model centre / scale, vMAP's field,
the integrated encoding that pads), the vmap backend, forward and every gradient — and only the
slots that received points take part in the step.
"""

from __future__ import annotations

import warnings
from unittest import mock

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchfield as bf
from batchfield import packed
from batchfield.encoding import FrequencyEncoding, IcosahedralEncoding, IntegratedEncoding
from batchfield.fused import OccupancyColourField
from batchfield.nn import Chain, OccupancyColourMLP, Parallel, StackedMLP


class PlainField(torch.nn.Module):
    """Not a StackedModule: the vmap backend."""

    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Linear(3, 8)
        self.b = torch.nn.Linear(8, 2)

    def forward(self, x: torch.Tensor, centre: torch.Tensor | None = None) -> torch.Tensor:
        if centre is not None:
            x = x - centre
        return self.b(torch.tanh(self.a(x)))


def _kinds():
    return {
        "mlp pieces": (lambda: StackedMLP(5, 12, 3, 2, skip_layers=(1,)), (3, 2), ()),
        "frequency chain": (
            lambda: Chain(FrequencyEncoding(4), StackedMLP(27, 16, 2, 1)),
            (3,),
            ("centre", "scale"),
        ),
        "icosahedral chain": (
            lambda: Chain(IcosahedralEncoding(4, 3), OccupancyColourMLP(66, 21, 8, 3)),
            (3,),
            (),
        ),
        "vmap field": (lambda: OccupancyColourField(8, 3), (3,), ("centre", "scale")),
        "view-dependent (Parallel)": (
            lambda: Chain(
                Parallel(FrequencyEncoding(3, base=1.0), FrequencyEncoding(2, base=1.0)),
                OccupancyColourMLP(21, 15, 8, 3),
            ),
            (3, 3),
            ("centre", "scale"),
        ),
        "integrated (pads)": (
            lambda: Chain(IntegratedEncoding(3), StackedMLP(21, 8, 2, 1)),
            (3, 3),
            (),
        ),
        "vmap backend": (PlainField, (3,), ("centre",)),
    }


KINDS = _kinds()


def _flatten(out):
    return out if isinstance(out, tuple) else (out,)


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from(sorted(KINDS)),
    counts=st.lists(st.integers(0, 40), min_size=1, max_size=6),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**31 - 1),
    subset=st.booleans(),
)
def test_packed_equals_a_loop_over_models(kind, counts, dtype, seed, subset):
    factory, widths, keywords = KINDS[kind]
    K = len(counts)
    g = torch.Generator().manual_seed(seed)
    bank = bf.ModelBank(factory, capacity=K + 1, seed=seed % 1000, dtype=dtype)
    bank.add(K + 1)
    bank.remove([0])  # slot 0 is dead: the live slots are 1 .. K
    live = bank.live_ids
    ids = live[::-1] if subset else None  # keyword tensors follow `ids` (default: live, ascending)
    order = ids if ids is not None else live
    model_ids = torch.tensor([s for s, n in zip(order, counts) for _ in range(n)], dtype=torch.long)
    perm = torch.randperm(model_ids.numel(), generator=g)
    model_ids = model_ids[perm]
    P = model_ids.numel()
    inputs = [torch.rand(P, w, generator=g, dtype=dtype) * 2 - 1 for w in widths]
    if kind == "integrated (pads)":
        inputs[1] = inputs[1].abs() * 1e-2  # per-point variances
    kwargs = {}
    if "centre" in keywords:
        kwargs["centre"] = torch.rand(K, 3, generator=g, dtype=dtype) * 0.2
    if "scale" in keywords:
        kwargs["scale"] = torch.rand(K, 1, generator=g, dtype=dtype) + 0.5
    if kind == "integrated (pads)":
        kwargs["kind"] = "diagonal"  # a plain keyword: passed on unchanged
    if P == 0:
        outs = _flatten(bank(*inputs, model_ids=model_ids, ids=ids, **kwargs))
        assert all(o.shape[0] == 0 for o in outs)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the padded paths say so once
        outs = _flatten(bank(*inputs, model_ids=model_ids, ids=ids, **kwargs))
    grads_out = [torch.randn(o.shape, generator=g, dtype=dtype) for o in outs]
    sum((o * w).sum() for o, w in zip(outs, grads_out)).backward()

    def close(got, want, msg=""):
        # float32: relative to the tensor's scale (a gradient summed over points cancels)
        scale = float(want.detach().abs().max()) if want.numel() else 0.0
        if dtype == torch.float64:
            torch.testing.assert_close(got, want, atol=1e-10 * (1 + scale), rtol=1e-8, msg=msg)
        else:
            torch.testing.assert_close(got, want, atol=2e-5 + 2e-4 * scale, rtol=1e-4, msg=msg)

    reached = []
    for position, slot in enumerate(order):
        mask = model_ids == slot
        if not bool(mask.any()):
            for name, leaf in bank.leaves.items():
                assert leaf.grad is None or not leaf.grad[slot].any(), (slot, name)
            continue
        reached.append(slot)
        model = bank.export(slot)
        kw = {k: v[position] if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}
        ref = _flatten(model(*(x[mask] for x in inputs), **kw))
        assert len(ref) == len(outs)
        for o, r in zip(outs, ref):
            close(o[mask], r)
        sum((r * w[mask]).sum() for r, w in zip(ref, grads_out)).backward()
        for name, p in model.named_parameters():
            got = bank.leaves[name].grad[slot]
            close(got, p.grad, msg=f"{kind}: {name} of slot {slot}")
    assert bank.step() == sorted(reached)


def test_gradients_reach_the_points_and_the_keywords():
    """Points and per-slot keyword tensors that require a gradient get it (the padded path)."""
    torch.manual_seed(0)
    bank = bf.ModelBank(
        lambda: Chain(FrequencyEncoding(3), StackedMLP(21, 8, 2, 1)),
        capacity=3,
        seed=1,
        dtype=torch.float64,
    )
    bank.add(3)
    x = torch.rand(11, 3, dtype=torch.float64, requires_grad=True)
    centre = torch.rand(3, 3, dtype=torch.float64, requires_grad=True)
    model_ids = torch.tensor([0, 2, 2, 1, 0, 2, 1, 1, 0, 2, 2])
    with pytest.warns(bf.engine.EngineFallbackWarning, match="pads packed points"):
        bank(x, model_ids=model_ids, centre=centre).sum().backward()
    gx, gc = x.grad.clone(), centre.grad.clone()
    x.grad = centre.grad = None
    for k in range(3):
        m = model_ids == k
        bank.export(k)(x[m], centre=centre[k]).sum().backward()
    torch.testing.assert_close(x.grad, gx)
    torch.testing.assert_close(centre.grad, gc)


def test_bad_packed_calls_name_the_fault():
    bank = bf.ModelBank(lambda: StackedMLP(3, 8, 2, 1), capacity=4, seed=0)
    bank.add(3)
    x = torch.rand(5, 3)
    with pytest.raises(ValueError, match=r"model_ids\[2\] = 3 is not one of the slots"):
        bank(x, model_ids=torch.tensor([0, 1, 3, 0, 1]))
    with pytest.raises(ValueError, match=r"model_ids\[0\] = -1"):
        bank(x, model_ids=torch.tensor([-1, 1, 1, 0, 1]))
    with pytest.raises(ValueError, match="1-D integer tensor"):
        bank(x, model_ids=torch.tensor([0.0, 1, 1, 0, 1]))
    with pytest.raises(ValueError, match="first \\(point\\) dimension must be 4"):
        bank(x, model_ids=torch.tensor([0, 1, 1, 0]))
    with pytest.raises(ValueError, match="model_ids must be a tensor"):
        bank(x, model_ids=[0, 1, 1, 0, 1])
    with pytest.raises(ValueError, match="not one of the slots evaluated"):
        bank(x, model_ids=torch.tensor([0, 1, 1, 0, 2]), ids=[0, 1])
    with pytest.raises(ValueError, match=r"expected a tensor .*model_ids"):
        bank([x[:2], x[2:]])
    nested = torch.nested.nested_tensor([x[:2], x[2:]])
    with pytest.raises(ValueError, match="nested tensor"):
        bank(nested)
    chain = bf.ModelBank(
        lambda: Chain(FrequencyEncoding(2), StackedMLP(15, 8, 2, 1)), capacity=2, seed=0
    )
    chain.add(2)
    with pytest.raises(ValueError, match=r"keyword 'centre' has shape \(5, 3\).*\[2, \*\]"):
        chain(x, model_ids=torch.tensor([0, 1, 1, 0, 1]), centre=torch.zeros(5, 3))


def test_packed_runs_in_the_engine_without_padding(monkeypatch):
    """On the CPU the engine evaluates the grouped points as they are: no padded batch is built
    (the padding path is never entered) and no warning is given."""
    from batchfield import packed

    if bf.fused.fused_kernel() is None:
        pytest.skip("the engine is not built")
    entered = []
    original = packed.pad_index
    monkeypatch.setattr("batchfield.bank.pad_index", lambda *a: entered.append(1) or original(*a))
    for factory, inputs in (
        (lambda: StackedMLP(3, 8, 2, 1), 1),
        (lambda: Chain(FrequencyEncoding(3), StackedMLP(21, 8, 2, 1)), 1),
        (lambda: OccupancyColourField(8, 3), 1),
        (
            lambda: Chain(
                Parallel(FrequencyEncoding(3), FrequencyEncoding(2)),
                OccupancyColourMLP(21, 15, 8, 3),
            ),
            2,
        ),
    ):
        bank = bf.ModelBank(factory, capacity=4, seed=0)
        bank.add(4)
        xs = [torch.rand(50, 3) for _ in range(inputs)]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = bank(*xs, model_ids=torch.randint(0, 4, (50,)))
        sum(o.sum() for o in _flatten(out)).backward()
    assert not entered


def test_the_vmap_backend_maps_per_model_keyword_tensors():
    """``bank(x, centre=c)`` means the same on both backends: a ``[K, 3]`` centre is one row per
    model under torch.vmap too, while a shared ``[3]`` one stays shared."""
    bank = bf.ModelBank(PlainField, seed=0, dtype=torch.float64)
    bank.add(4)
    x = torch.rand(4, 10, 3, dtype=torch.float64)
    per_model, shared = torch.rand(4, 3, dtype=torch.float64), torch.rand(3, dtype=torch.float64)
    assert bank.backend == "vmap"
    y, z = bank(x, centre=per_model), bank(x, centre=shared)
    for k in range(4):
        model = bank.export(k)
        torch.testing.assert_close(y[k], model(x[k], centre=per_model[k]))
        torch.testing.assert_close(z[k], model(x[k], centre=shared))


@given(
    keys=st.lists(st.integers(0, 40), max_size=300),
    spare=st.integers(0, 5),
    engine=st.booleans(),
)
def test_grouping_is_a_stable_sort_by_key(keys, spare, engine):
    """The rows grouped by key (the engine's counting sort, or torch's stable argsort without it)
    against Python's stable sort, and ``inverse`` undoes ``order``."""
    t = torch.tensor(keys, dtype=torch.int64)
    n_keys = (max(keys) + 1 if keys else 0) + spare
    with mock.patch.object(packed, "fused_kernel", packed.fused_kernel if engine else lambda: None):
        order, inverse = packed._grouping(t, n_keys)
    want = sorted(range(len(keys)), key=lambda i: keys[i])
    assert order.tolist() == want
    assert order.dtype == inverse.dtype == torch.int64
    assert torch.equal(order[inverse], torch.arange(len(keys)))


def test_the_engine_grouping_names_a_key_out_of_range():
    kernel = bf.fused.fused_kernel()
    if kernel is None:
        pytest.skip("the engine is not built")
    with pytest.raises(RuntimeError, match=r"keys\[1\] = 7 is outside \[0, 5\)"):
        kernel.group_rows(torch.tensor([0, 7, 2]), 5)
    with pytest.raises(RuntimeError, match="1-D int64"):
        kernel.group_rows(torch.tensor([0.0, 1.0]), 5)
