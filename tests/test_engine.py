"""The fused engine (batchfield.engine) equals per-model torch.nn references over random
architectures: depth, widths, skip layers, heads, activations, input pieces, row blocks (fewer
models than threads), float32 and float64 — forward and backward."""

from __future__ import annotations

import itertools
import os
import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import batchfield as bf
from batchfield.encoding import FrequencyEncoding, IcosahedralEncoding, IntegratedEncoding
from batchfield.engine import FourierStage, Layer, engine_unavailable, run_program
from batchfield.fused import fused_kernel, fused_kernel_error

KERNEL = fused_kernel()
if KERNEL is None and os.environ.get("CI"):  # CI must build the kernel: never skip there
    raise RuntimeError(f"the fused kernel did not build in CI: {fused_kernel_error()}")
needs_kernel = pytest.mark.skipif(
    KERNEL is None, reason=f"fused kernel unavailable: {fused_kernel_error()}"
)


def plain_mlp(mlp: bf.StackedMLP, x_pieces, relu=True):
    """A StackedMLP written out with torch ops for one model (its own parameters)."""
    x = torch.cat(x_pieces, -1)
    h = x
    act = torch.relu if relu else (lambda z: z)
    for i, layer in enumerate(mlp.layers):
        inp = torch.cat([h, x], -1) if i in mlp.skip_layers else h
        h = act(inp @ layer.weight.T + (layer.bias if layer.bias is not None else 0))
    if mlp.head is None:
        return h
    out = h @ mlp.head.weight.T + (mlp.head.bias if mlp.head.bias is not None else 0)
    return torch.sigmoid(out) if isinstance(mlp.output_activation, nn.Sigmoid) else out


@st.composite
def mlp_case(draw):
    layers = draw(st.integers(1, 5))
    skips = draw(st.lists(st.integers(1, max(layers - 1, 1)), unique=True, max_size=2))
    return {
        "pieces": draw(st.lists(st.integers(1, 9), min_size=1, max_size=3)),
        "hidden": draw(st.sampled_from([1, 3, 8, 17, 32, 64, 100])),
        "layers": layers,
        "skips": tuple(s for s in skips if s < layers),
        "out": draw(st.sampled_from([None, 1, 3, 4])),
        "relu": draw(st.booleans()),
        "sigmoid": draw(st.booleans()),
        "bias": draw(st.booleans()),
        "K": draw(st.integers(1, 7)),
        "N": draw(st.sampled_from([1, 5, 64, 300, 700])),
        "dtype": draw(st.sampled_from([torch.float32, torch.float64])),
        "seed": draw(st.integers(0, 2**20)),
    }


@needs_kernel
@settings(max_examples=60, deadline=None)
@given(case=mlp_case())
def test_engine_mlp_equals_per_model_reference_forward_and_backward(case):
    torch.manual_seed(case["seed"])
    dtype = case["dtype"]

    def factory():
        return bf.StackedMLP(
            sum(case["pieces"]),
            case["hidden"],
            case["layers"],
            case["out"],
            skip_layers=case["skips"],
            activation="relu" if case["relu"] else "identity",
            output_activation="sigmoid" if case["sigmoid"] else None,
            bias=case["bias"],
        )

    K, N = case["K"], case["N"]
    bank = bf.ModelBank(factory, capacity=K, seed=case["seed"], dtype=dtype)
    bank.add(K)
    pieces = [torch.randn(K, N, w, dtype=dtype) for w in case["pieces"]]
    out = bank(*pieces)
    assert type(out.grad_fn).__name__ == "_ProgramBackward"  # the engine ran
    weights = torch.randn_like(out)
    (out * weights).sum().backward()
    tol = {"rtol": 2e-4, "atol": 2e-5} if dtype == torch.float32 else {"rtol": 1e-9, "atol": 1e-11}
    for k in range(K):
        model = bank.export(k)
        ref = plain_mlp(model, [p[k] for p in pieces], relu=case["relu"])
        torch.testing.assert_close(out[k], ref, **tol)
        (ref * weights[k]).sum().backward()
        for name, p in model.named_parameters():
            torch.testing.assert_close(bank.leaves[name].grad[k], p.grad, **tol, msg=name)


@needs_kernel
@settings(max_examples=25, deadline=None)
@given(
    trunk=st.integers(1, 9),
    colour=st.integers(0, 6),
    hidden=st.sampled_from([4, 16, 32]),
    layers=st.integers(1, 4),
    K=st.integers(2, 5),
    N=st.sampled_from([3, 129, 600]),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**20),
)
def test_engine_runs_the_occupancy_colour_decoder(trunk, colour, hidden, layers, K, N, dtype, seed):
    skips = (2,) if layers > 2 else ()
    bank = bf.ModelBank(
        lambda: bf.OccupancyColourMLP(trunk, colour, hidden, layers, skip_layers=skips),
        capacity=K,
        seed=seed,
        dtype=dtype,
    )
    bank.add(K)
    g = torch.Generator().manual_seed(seed)
    t = torch.randn(K, N, trunk, dtype=dtype, generator=g)
    c = torch.randn(K, N, colour, dtype=dtype, generator=g) if colour else None
    logit, rgb = bank(t) if c is None else bank(t, c)
    assert type(logit.grad_fn).__name__ == "_ProgramBackward"
    (logit.square().sum() + (rgb * 0.3).sum()).backward()
    tol = {"rtol": 2e-4, "atol": 2e-5} if dtype == torch.float32 else {"rtol": 1e-9, "atol": 1e-11}
    for k in range(K):
        model = bank.export(k)  # a single model: the layer path
        ref_logit, ref_rgb = model(t[k], None if c is None else c[k])
        torch.testing.assert_close(logit[k], ref_logit, **tol)
        torch.testing.assert_close(rgb[k], ref_rgb, **tol)
        (ref_logit.square().sum() + (ref_rgb * 0.3).sum()).backward()
        for name, p in model.named_parameters():
            torch.testing.assert_close(bank.leaves[name].grad[k], p.grad, **tol, msg=name)


@needs_kernel
def test_chain_of_an_encoding_and_an_mlp_takes_the_engine():
    bank = bf.ModelBank(
        lambda: bf.Chain(FrequencyEncoding(6), bf.StackedMLP(39, 64, 4, 1, skip_layers=(2,))),
        seed=0,
    )
    ids = bank.add(16)
    x = torch.rand(16, 512, 3)
    y = bank(x)
    assert bank.backend == "stacked" and type(y.grad_fn).__name__ == "_ProgramBackward"
    y.square().mean().backward()
    assert bank.step() == ids
    plain = bank.export(3)
    torch.testing.assert_close(bank(x[3:4], ids=[3])[0], plain(x[3]), rtol=1e-4, atol=1e-5)


def test_sequential_of_stacked_modules_warns_and_falls_back_to_vmap():
    with pytest.warns(UserWarning, match=r"Sequential of batchfield stacked modules.*Chain"):
        bank = bf.ModelBank(lambda: nn.Sequential(FrequencyEncoding(2), bf.StackedMLP(15, 8, 2, 1)))
    assert bank.backend == "vmap"


def test_chain_rejects_modules_with_plain_parameters():
    with pytest.raises(ValueError, match=r"member 1 \(Linear\) has parameters"):
        bf.Chain(FrequencyEncoding(2), nn.Linear(15, 1))
    with pytest.raises(ValueError, match="at least one"):
        bf.Chain()


@needs_kernel
def test_where_the_engine_does_not_apply_the_layer_path_runs_and_says_why(monkeypatch):
    """Every fallback warns once (EngineFallbackWarning, not a log line) with its reason."""
    monkeypatch.setattr(bf.engine, "_said", set())  # (said once per process otherwise)
    cases = {
        "activation other than": (3, "tanh", False),
        "require a gradient": (3, "relu", True),
    }
    for what, (K, act, grad) in cases.items():
        bank = bf.ModelBank(lambda a=act: bf.StackedMLP(3, 8, 2, 1, activation=a), seed=0)
        bank.add(K)
        x = torch.randn(K, 10, 3, requires_grad=grad)
        with pytest.warns(bf.engine.EngineFallbackWarning, match=what):
            y = bank(x)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # once per kind and reason
            bank(x)
        assert type(y.grad_fn).__name__ != "_ProgramBackward", what
        if grad:  # double backward works on the layer path (an eikonal term, say)
            (g,) = torch.autograd.grad(y.sum(), x, create_graph=True)
            g.square().sum().backward()


@needs_kernel
def test_integrated_encoding_with_variances_that_need_a_gradient_takes_the_layer_path(monkeypatch):
    """The damped stage gives the variances no gradient: when they require one, the chain runs on
    the layer path (and says why), and the variances' gradient is torch's."""
    monkeypatch.setattr(bf.engine, "_said", set())
    bank = bf.ModelBank(lambda: bf.Chain(IntegratedEncoding(3), bf.StackedMLP(21, 8, 2, 1)), seed=0)
    bank.add(2)
    x = torch.rand(2, 20, 3)
    v = torch.full((2, 20, 3), 0.01, requires_grad=True)
    with pytest.warns(bf.engine.EngineFallbackWarning, match="variances require a gradient"):
        y = bank(x, v, kind="diagonal")
    assert type(y.grad_fn).__name__ != "_ProgramBackward"
    y.sum().backward()
    model = bank.export(1)
    v1 = v.detach()[1].clone().requires_grad_(True)
    model(x[1], v1, kind="diagonal").sum().backward()
    torch.testing.assert_close(v.grad[1], v1.grad)
    with torch.no_grad():  # without a gradient: the engine, equal to the layer path
        fast = bank(x, v.detach(), kind="diagonal")
        torch.testing.assert_close(fast, y.detach(), rtol=1e-5, atol=1e-6)
    with pytest.raises(TypeError, match="forward"):  # no covariance: the forward's own error
        bank(x)
    with pytest.raises(ValueError, match="covariance has shape"):
        bank(x, v.detach()[:, :, :2])


@needs_kernel
def test_the_engine_refuses_variances_without_a_stage_or_of_the_wrong_shape():
    x = torch.rand(2, 5, 3)
    w, b = torch.randn(2, 4, 3), torch.randn(2, 4)
    no_stage = dict(directions=[], base_frequency=[], groups=[], cosines=[], variances=[])
    settings = dict(sources=[[0]], activations=[0], returned=[0], save=False, counts=None)

    def forward(**changes):
        args = {"inputs": [x], "weights": [w], "biases": [b], **no_stage, **settings, **changes}
        return KERNEL.chain_forward(**args)

    with pytest.raises(RuntimeError, match="variances without a stage"):
        forward(variances=[torch.rand(2, 5, 3)])
    eye = torch.eye(3).expand(2, 3, 3).contiguous()
    with pytest.raises(RuntimeError, match="variances must be"):
        forward(
            weights=[torch.randn(2, 4, 9)],
            directions=[eye],
            base_frequency=[1.0],
            groups=[[0, 1]],
            cosines=[True],
            variances=[torch.rand(2, 5, 2)],
            sources=[[0, 1]],
        )
    with pytest.raises(RuntimeError, match="counts must be"):
        forward(inputs=[x[0]], counts=torch.tensor([5]))
    with pytest.raises(RuntimeError, match="packed input 0 must be"):
        forward(inputs=[x[0]], counts=torch.tensor([2, 4]))


@needs_kernel
def test_run_program_checks_its_program():
    x = torch.randn(2, 4, 3)
    w = torch.randn(2, 5, 3)
    with pytest.raises(RuntimeError, match="reads source 3"):
        run_program([x], [Layer(w, None, (3,), 0)], [0])
    with pytest.raises(RuntimeError, match="has 3 inputs, its sources give 6"):
        run_program([x], [Layer(w, None, (0, 0), 0)], [0])
    assert engine_unavailable([x.double()], [Layer(w, None, (0,), 0)]) is None
    assert "CPU-only" in (engine_unavailable([x.to("meta")], [Layer(w, None, (0,), 0)]) or "")


@needs_kernel
def test_output_buffers_are_reused_only_when_nothing_refers_to_them():
    """The engine keeps its layer-output buffers for the next call (no fresh pages per step), but
    never hands out one that a live tensor, view or autograd graph still uses."""
    bank = bf.ModelBank(lambda: bf.StackedMLP(3, 16, 3, 2), seed=0)
    bank.add(4)
    x1, x2 = torch.randn(4, 50, 3), torch.randn(4, 50, 3)
    with torch.no_grad():
        y1 = bank(x1)
        first = y1.data_ptr()
        copy = y1.clone()
        view = y1[1:]
        y2 = bank(x2)  # y1 is alive: other buffers
        assert torch.equal(y1, copy) and y1.data_ptr() != y2.data_ptr()
        del y1
        y3 = bank(x1)
        assert torch.equal(view, copy[1:])  # a view keeps its buffer
        del y3, view
        y4 = bank(x1)
        assert y4.data_ptr() != y2.data_ptr() and torch.equal(y4, copy)
        del y4
        # steady state: a freed buffer is taken again (the pool is per process, so which one
        # depends on earlier calls; from the second call on it is always the same)
        ptrs = []
        for _ in range(4):
            y = bank(x1)
            ptrs.append(y.data_ptr())
            del y
        assert len(set(ptrs[1:])) == 1 and first != y2.data_ptr()
        y = bank(x1)
        assert fused_kernel().in_pool(y)  # the steady state is the pool's, not malloc's luck
        del y
    y = bank(x1)  # with a graph: the saved outputs are not reused before the backward
    (y * bank(x2)).sum().backward()
    assert torch.isfinite(bank.leaves["head.weight"].grad).all()


@needs_kernel
def test_a_full_buffer_pool_still_reuses_buffers_for_the_current_shapes():
    """A process that ran many shapes before (a test suite, a sweep) fills the pool; new shapes
    then take the place of free buffers instead of being allocated fresh on every call."""
    kernel = fused_kernel()
    bank = bf.ModelBank(lambda: bf.StackedMLP(3, 8, 3, 2), seed=0)
    bank.add(2)
    capacity = bf.engine.buffer_pool().capacity
    with torch.no_grad():
        n = 1
        while bf.engine.buffer_pool().entries < capacity:  # distinct shapes until it is full
            bank(torch.randn(2, n, 3))
            n += 1
        held = bank(torch.randn(2, 1, 3))  # a live output is never evicted
        x = torch.randn(2, 100_003, 3)
        ptrs = []
        for _ in range(3):
            y = bank(x)
            ptrs.append(y.data_ptr())
            assert kernel.in_pool(y)
            del y
        assert len(set(ptrs)) == 1
        pool = bf.engine.buffer_pool()
        assert pool.entries == capacity and pool.free < capacity
        assert kernel.in_pool(held)
        freed = bf.engine.release_buffers()
        after = bf.engine.buffer_pool()
        assert freed > 0 and after.free == 0 and after.entries >= 1  # `held` stays pooled
        assert kernel.in_pool(held) and torch.isfinite(held).all()
        del held
        assert bf.engine.buffer_pool().free >= 1  # its buffer is free now, and stays pooled


@needs_kernel
def test_engine_outputs_can_be_modified_in_place():
    bank = bf.ModelBank(lambda: bf.StackedMLP(3, 16, 3, 2), seed=0)
    bank.add(4)
    x = torch.randn(4, 50, 3)
    y = bank(x)
    assert y._base is None
    y.mul_(2)
    y.sum().backward()
    g = bank.leaves["head.bias"].grad[:4]
    torch.testing.assert_close(g, torch.full_like(g, 100.0))  # d(2 Σ y)/d bias = 2 · 50 points


def _away_from_kinks(bank, x, rest, kw, gap=1e-5):
    """``x`` with every point whose pre-activation in some layer of its model lies within ``gap``
    of zero moved by a relative 1e-3 (until none does). At such a point float32 rounding decides
    which side of the ReLU's kink it falls on, and the engine and torch, summing in different
    orders, may take different sides: both right to rounding, their gradients a whole unit apart
    (seen: one point of 300, an icosahedral direction's gradient off by 0.48 of 43; moved by
    1e-5 of itself, the two agree to 6e-7)."""
    x = x.clone()
    for k in range(x.shape[0]):
        model = bank.export(k).double()
        layers = [m for m in model.modules() if type(m).__name__ == "StackedLinear"]
        for _ in range(10):
            pre: list[torch.Tensor] = []
            hooks = [
                m.register_forward_hook(lambda m, i, o, pre=pre: pre.append(o.clone()))
                for m in layers
            ]
            kwk = {n: (v if n == "kind" else v[k].double()) for n, v in kw.items()}
            with torch.no_grad():
                model(x[k].double(), *(a[k].double() for a in rest), **kwk)
            for h in hooks:
                h.remove()
            near = torch.zeros(x.shape[1], dtype=torch.bool)
            for z in pre:
                near |= (z.abs() < gap).reshape(x.shape[1], -1).any(dim=1)
            if not near.any():
                break
            x[k, near] *= 1 + 1e-3
    return x


@needs_kernel
@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from(["frequency", "icosahedral", "integrated", "integrated full"]),
    bands=st.integers(1, 7),
    split=st.integers(0, 7),
    include_input=st.booleans(),
    min_exponent=st.integers(-2, 2),
    hidden=st.sampled_from([5, 16, 33, 64]),
    layers=st.integers(1, 4),
    K=st.integers(1, 4),
    N=st.sampled_from([1, 7, 300]),
    chunk=st.sampled_from([1024, 64]),
    normalise=st.booleans(),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**20),
)
def test_engine_stage_equals_the_encoding_in_torch(
    kind,
    bands,
    split,
    include_input,
    min_exponent,
    hidden,
    layers,
    K,
    N,
    chunk,
    normalise,
    dtype,
    seed,
):
    """A chain of an encoding and an MLP runs as one program with the encoding as the engine's
    Fourier stage: outputs and every gradient (the icosahedral directions' included) equal the
    exported single models evaluated in torch, over bands, band splits, widths, depths, skips,
    chunking, per-model normalisation and both dtypes; the integrated encoding (the damped stage)
    with per-point variances or full covariances."""
    skips = (layers - 1,) if layers > 2 else ()
    if kind in ("frequency", "integrated", "integrated full"):
        cls = FrequencyEncoding if kind == "frequency" else IntegratedEncoding
        enc = lambda: cls(  # noqa: E731
            bands, min_exponent=min_exponent, include_input=include_input
        )
        width = enc().out_features

        def factory():
            return bf.Chain(enc(), bf.StackedMLP(width, hidden, layers, 2, skip_layers=skips))
    else:
        trunk = 1 + split % bands

        def factory():
            e = IcosahedralEncoding(bands, trunk)
            d = bf.OccupancyColourMLP(
                e.trunk_features, e.colour_features, hidden, layers, skip_layers=skips
            )
            return bf.Chain(e, d)

    bank = bf.ModelBank(factory, capacity=K, seed=seed, dtype=dtype)
    bank.add(K)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # distinct directions per model
        for p in bank.leaves.values():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=dtype))
    x = (torch.rand(K, N, 3, generator=g, dtype=dtype) * 2 - 1) * 1.5
    args: tuple = (x,)
    if kind == "integrated":  # per-point variances, from none to damping the low bands away
        v = torch.rand(K, N, 3, generator=g, dtype=dtype) ** 3 * 0.5
        args = (x, v)
    elif kind == "integrated full":  # full covariances A Aᵀ (only their diagonals count)
        a = torch.randn(K, N, 3, 3, generator=g, dtype=dtype) * 0.2
        args = (x, a @ a.transpose(-1, -2))
    kw = {}
    if normalise:
        kw = {
            "centre": torch.randn(K, 3, generator=g, dtype=dtype) * 0.1,
            "scale": torch.rand(K, 1, generator=g, dtype=dtype) + 1,
        }
    if kind.startswith("integrated"):
        kw["kind"] = "diagonal" if kind == "integrated" else "full"
    if dtype == torch.float32:
        x = _away_from_kinks(bank, x, args[1:], kw)
        args = (x, *args[1:])
    previous = KERNEL.set_chunk_rows(chunk)
    try:
        out = bank(*args, **kw)
        outs = out if isinstance(out, tuple) else (out,)
        assert type(outs[0].grad_fn).__name__ == "_ProgramBackward"  # the stage ran in the engine
        sum(o.square().sum() * (0.5 + i) for i, o in enumerate(outs)).backward()
    finally:
        KERNEL.set_chunk_rows(previous)
    tol = {"rtol": 5e-4, "atol": 5e-5} if dtype == torch.float32 else {"rtol": 1e-8, "atol": 1e-10}
    for k in range(K):
        model = bank.export(k)  # a single model: the encoding in torch, the layer path
        kwk = {n: (v if n == "kind" else v[k]) for n, v in kw.items()}
        ref = model(*(a[k] for a in args), **kwk)
        refs = ref if isinstance(ref, tuple) else (ref,)
        for o, r in zip(outs, refs):
            torch.testing.assert_close(o[k], r, **tol)
        sum(r.square().sum() * (0.5 + i) for i, r in enumerate(refs)).backward()
        for name, p in model.named_parameters():
            scale = p.grad.abs().max().item() + 1
            err = (bank.leaves[name].grad[k] - p.grad).abs().max().item()
            assert err <= tol["rtol"] * 10 * scale, (name, err)


@needs_kernel
def test_vmap_field_runs_as_one_engine_program():
    """OccupancyColourField has no kernel of its own: its program is the icosahedral stage and the
    decoder's layers, read from its modules."""
    from batchfield.engine import FourierStage
    from batchfield.fused import OccupancyColourField

    bank = bf.ModelBank(OccupancyColourField, capacity=3, seed=0)
    bank.add(3)
    x = torch.rand(3, 50, 3)
    with bank._swapped(dict(bank.leaves)):
        stage, program, outputs = bank._template._program(x)
    assert isinstance(stage, FourierStage) and stage.groups == (0, 4, 6) and not stage.cosines
    assert len(program) == 4 + 3 and outputs == [4, 6]  # trunk, head, colour layer, colour out
    kernel = fused_kernel()
    assert not hasattr(kernel, "forward")  # the former field-specific kernel is gone
    logit, _ = bank(x)
    assert type(logit.grad_fn).__name__ == "_ProgramBackward"


@needs_kernel
def test_engine_flushes_denormals_only_inside_itself():
    """The engine computes with denormals flushed to zero (so tiny gradients cannot slow it
    down); the caller's floating-point mode is left as it was."""
    tiny = torch.tensor([1e-40], dtype=torch.float32)
    assert (tiny * 1.0).item() != 0.0  # IEEE here: a denormal survives a product
    bank = bf.ModelBank(lambda: bf.StackedMLP(3, 16, 2, 1), capacity=3, seed=0)
    bank.add(3)
    x = torch.rand(3, 50, 3)
    out = bank(x)
    out.sum().backward()
    assert type(out.grad_fn).__name__ == "_ProgramBackward"
    assert (tiny * 1.0).item() != 0.0  # still IEEE after the engine's forward and backward
    for k in range(3):  # and the results are the per-model ones
        torch.testing.assert_close(out[k], bank.export(k)(x[k]), rtol=2e-4, atol=2e-5)
    # inside the engine a denormal is zero: a field whose every activation is denormal gives 0
    # there, and a few 1e-39 in torch (a mutant without the flush gives the torch values)
    field = bf.StackedMLP(3, 16, 2, 1)
    with torch.no_grad():
        for p in field.parameters():
            p.zero_()
        field.layers[0].weight.fill_(1e-20)  # 1e-20 * 1e-20 * 3 = 3e-40: denormal
        field.layers[1].weight.fill_(1 / 16)
        field.head.weight.fill_(1.0)
    flat = bf.ModelBank(lambda: bf.StackedMLP(3, 16, 2, 1), capacity=1, seed=0)
    flat.add(1, init=[field])
    points = torch.full((1, 4, 3), 1e-20)
    with torch.no_grad():
        ieee = flat.export(0)(points[0])
        inside = flat(points)
    assert (ieee > 0).all() and (ieee < 1.2e-38).all()  # torch keeps the denormals
    assert (inside == 0).all(), inside  # the engine flushed them
    assert (tiny * 1.0).item() != 0.0


@needs_kernel
@settings(max_examples=30, deadline=None)
@given(
    widths=st.lists(st.integers(1, 2048), min_size=1, max_size=6),
    element=st.sampled_from([4, 8]),
    cap=st.sampled_from([None, 37, 100, 4096]),
)
def test_chunks_of_wide_layers_fit_in_l2(widths, element, cap):
    """The engine's chunk height: at most the set cap (1024 by default), and for wide layers few
    enough rows that a layer's input and output fit in one core's L2 together (never below 64
    rows unless the cap is lower)."""
    previous = KERNEL.set_chunk_rows(cap) if cap is not None else None
    try:
        rows = KERNEL.chunk_rows(widths, widths[::-1], element)
        limit = cap if cap is not None else 1024
        widest = max(widths)
        assert 1 <= rows <= limit
        assert rows * 2 * widest * element <= KERNEL.l2_bytes() or rows == min(64, limit)
        if 2 * widest * element * limit <= KERNEL.l2_bytes():
            assert rows == limit  # narrow layers: the cap
    finally:
        if previous is not None:
            KERNEL.set_chunk_rows(previous)


@needs_kernel
def test_chunk_rows_rejects_bad_arguments():
    with pytest.raises(RuntimeError, match="element_size"):
        KERNEL.chunk_rows([64], [64], 0)
    with pytest.raises(RuntimeError, match="one input and one output width"):
        KERNEL.chunk_rows([64, 64], [64], 4)


def _stage_reference(x, dirs, f0, groups, cosines):
    """A stage's pieces in plain torch: ``x``, then its band groups."""
    phase = f0 * torch.einsum("knd,kjd->knj", x, dirs)
    bands = []
    for band in range(groups[-1]):
        p = phase * 2.0**band
        bands.append(torch.cat([torch.sin(p), torch.cos(p)], -1) if cosines else torch.sin(p))
    return [x] + [torch.cat(bands[a:b], -1) for a, b in itertools.pairwise(groups)]


@needs_kernel
@settings(max_examples=25, deadline=None)
@given(
    K=st.integers(1, 3),
    N=st.integers(1, 40),
    packed=st.booleans(),
    cos0=st.booleans(),
    cos1=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_two_stages_one_per_input_equal_torch(K, N, packed, cos0, cos1, seed):
    """A program with two Fourier stages (a position and a view direction, each with its own
    trainable directions, bands and groups): outputs and every gradient, directions included,
    equal plain torch in float64 — dense [K, N, D] and packed."""
    g = torch.Generator().manual_seed(seed)
    dt = torch.float64
    stages = [
        FourierStage(
            torch.randn(K, 5, 3, generator=g, dtype=dt).requires_grad_(), 1.5, (0, 2, 3), cos0
        ),
        FourierStage(
            torch.randn(K, 4, 3, generator=g, dtype=dt).requires_grad_(), 1.0, (0, 2), cos1
        ),
    ]
    widths = stages[0].piece_widths(3) + stages[1].piece_widths(3)  # pieces 0..2, then 3..4
    # layer 0 reads the position's pieces 0, 1; layer 1 (the head) reads layer 0, the position's
    # piece 2 and the direction's pieces 3, 4
    w0 = torch.randn(K, 6, widths[0] + widths[1], generator=g, dtype=dt).requires_grad_()
    w1 = torch.randn(K, 2, 6 + widths[2] + widths[3] + widths[4], generator=g, dtype=dt)
    w1.requires_grad_()
    b0 = torch.randn(K, 6, generator=g, dtype=dt).requires_grad_()
    layers = [Layer(w0, b0, (0, 1), 1), Layer(w1, None, (5, 2, 3, 4), 0)]
    x = torch.rand(K, N, 3, generator=g, dtype=dt)
    d = torch.rand(K, N, 3, generator=g, dtype=dt)
    if packed:
        counts = torch.randint(0, N + 1, (K,), generator=g)
        rows = int(counts.sum())
        xs, ds = x.reshape(-1, 3)[:rows], d.reshape(-1, 3)[:rows]
        assert engine_unavailable([xs, ds], layers, stages, counts) is None
        (y,) = run_program([xs, ds], layers, [1], stages, counts)
        firsts = torch.cumsum(counts, 0) - counts
        segments = [(k, int(firsts[k]), int(counts[k])) for k in range(K)]
    else:
        assert engine_unavailable([x, d], layers, stages) is None
        (y,) = run_program([x, d], layers, [1], stages)
    gy = torch.randn(y.shape, generator=g, dtype=dt)
    params = [w0, b0, w1, stages[0].directions, stages[1].directions]
    got = torch.autograd.grad((y * gy).sum(), params)
    if packed:
        ref_y = torch.zeros_like(y)
        ref_loss = 0
        for k, a, n in segments:
            pk = _stage_reference(
                xs[None, a : a + n], stages[0].directions[k : k + 1], 1.5, (0, 2, 3), cos0
            )
            pk += _stage_reference(
                ds[None, a : a + n], stages[1].directions[k : k + 1], 1.0, (0, 2), cos1
            )
            h = torch.relu(torch.cat([pk[0], pk[1]], -1) @ w0[k].T + b0[k])
            yk = torch.cat([h, pk[2], pk[3], pk[4]], -1) @ w1[k].T
            ref_y[a : a + n] = yk[0].detach()
            ref_loss = ref_loss + (yk[0] * gy[a : a + n]).sum()
    else:
        pk = _stage_reference(x, stages[0].directions, 1.5, (0, 2, 3), cos0)
        pk += _stage_reference(d, stages[1].directions, 1.0, (0, 2), cos1)
        h = torch.relu(torch.cat([pk[0], pk[1]], -1) @ w0.transpose(1, 2) + b0[:, None])
        ref = torch.cat([h, pk[2], pk[3], pk[4]], -1) @ w1.transpose(1, 2)
        ref_y, ref_loss = ref.detach(), (ref * gy).sum()
    torch.testing.assert_close(y, ref_y, atol=1e-10, rtol=1e-9)
    if not isinstance(ref_loss, int):
        want = torch.autograd.grad(ref_loss, params, allow_unused=True)
        for name, a, b in zip(["w0", "b0", "w1", "dirs0", "dirs1"], got, want):
            b = torch.zeros_like(a) if b is None else b
            torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-8, msg=name)
