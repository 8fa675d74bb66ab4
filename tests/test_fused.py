"""The fused occupancy-colour field equals the layer path and a per-model reference."""

from __future__ import annotations

import os

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchfield as bf
from batchfield import _backend, engine
from batchfield.encoding import IcosahedralEncoding
from batchfield.fused import OccupancyColourField, fused_kernel, fused_kernel_error
from batchfield.nn import OccupancyColourMLP

KERNEL = fused_kernel()
if KERNEL is None and os.environ.get("CI"):  # CI must build the kernel: never skip there
    raise RuntimeError(f"the fused kernel did not build in CI: {fused_kernel_error()}")
needs_kernel = pytest.mark.skipif(
    KERNEL is None, reason=f"fused kernel unavailable: {fused_kernel_error()}"
)


def reference(model: OccupancyColourField, x: torch.Tensor, masks=None, colour_mask=None):
    """The same network written out for one model: features by torch.sin per band, torch.cat.

    With ``masks`` (one per trunk layer) and ``colour_mask`` given, the ReLUs take them instead of
    the sign of their input — the kernel's own masks, from its saved activations: near a ReLU's
    kink float32 and float64 may pick different sides, which changes a gradient discontinuously;
    with the masks fixed both compute the same function."""

    def relu(z, mask):
        return torch.relu(z) if mask is None else z * mask

    enc, dec = model.encoding, model.decoder
    proj = x @ enc.directions.T
    bands = [torch.sin(f * proj) for f in enc.freqs.tolist()]
    trunk_in = torch.cat([x, *bands[: enc.trunk_frequencies]], -1)
    colour_in = torch.cat([x[..., :0], *bands[enc.trunk_frequencies :]], -1)
    h = trunk_in
    for i, layer in enumerate(dec.trunk.layers):
        inp = torch.cat([h, trunk_in], -1) if i in dec.trunk.skip_layers and i > 0 else h
        h = relu(inp @ layer.weight.T + layer.bias, None if masks is None else masks[i])
    logit = h @ dec.trunk.head.weight.T + dec.trunk.head.bias
    z = torch.cat([h, colour_in], -1) @ dec.colour_hidden.weight.T + dec.colour_hidden.bias
    rgb = torch.sigmoid(relu(z, colour_mask) @ dec.colour_out.weight.T + dec.colour_out.bias)
    return logit, rgb


architectures = st.tuples(
    st.integers(1, 12),  # hidden
    st.integers(1, 4),  # num_layers
    st.integers(1, 6),  # num_frequencies
    st.data(),
)


@needs_kernel
@settings(max_examples=40, deadline=None)
@given(arch=architectures, K=st.integers(1, 5), N=st.integers(1, 9), seed=st.integers(0, 2**16))
def test_fused_bank_equals_per_model_reference(arch, K, N, seed):
    hidden, layers, freqs, data = arch
    chunk = data.draw(st.sampled_from([2048, 1, 4]))  # rows of a task at a time
    previous = KERNEL.set_chunk_rows(chunk)
    try:
        check_bank_against_reference(hidden, layers, freqs, data, K, N, seed)
    finally:
        KERNEL.set_chunk_rows(previous)


def check_bank_against_reference(hidden, layers, freqs, data, K, N, seed):
    trunk_freqs = data.draw(st.integers(1, freqs))
    skips = tuple(data.draw(st.sets(st.integers(1, layers - 1))) if layers > 1 else ())
    samples = data.draw(st.sampled_from([None, 1, 3]))
    trainable = data.draw(st.booleans())

    def factory():
        return OccupancyColourField(
            hidden,
            layers,
            num_frequencies=freqs,
            trunk_frequencies=trunk_freqs,
            skip_layers=skips,
            trainable_directions=trainable,
            fused=True,
        )

    bank = bf.ModelBank(factory, capacity=K, seed=seed, dtype=torch.float64)
    bank.add(K)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # move off the icosahedral axes and the zero bias: a generic point
        for p in bank.leaves.values():
            p.add_(0.1 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    shape = (K, N, 3) if samples is None else (K, N, samples, 3)
    x = torch.rand(shape, generator=g, dtype=torch.float64) * 2 - 1
    logit, rgb = bank(x)
    assert logit.shape == (*shape[:-1], 1) and rgb.shape == (*shape[:-1], 3)
    with torch.no_grad():  # inference saves nothing (per-model scratch): the same numbers
        inf_logit, inf_rgb = bank(x)
    torch.testing.assert_close(inf_logit, logit.detach(), rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(inf_rgb, rgb.detach(), rtol=1e-12, atol=1e-13)
    up_l = torch.randn(logit.shape, generator=g, dtype=torch.float64)
    up_c = torch.randn(rgb.shape, generator=g, dtype=torch.float64)
    ((logit * up_l).sum() + (rgb * up_c).sum()).backward()
    for k in range(K):
        model = bank.export(k).double()
        params = dict(model.named_parameters())
        ref_logit, ref_rgb = reference(model, x[k])
        torch.testing.assert_close(logit[k], ref_logit, rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(rgb[k], ref_rgb, rtol=1e-9, atol=1e-10)
        ((ref_logit * up_l[k]).sum() + (ref_rgb * up_c[k]).sum()).backward()
        for name, p in params.items():
            torch.testing.assert_close(
                bank.leaves[name].grad[k], p.grad, rtol=1e-8, atol=1e-9, msg=name
            )


@needs_kernel
@settings(max_examples=60, deadline=None)
@given(
    M=st.integers(1, 40),
    W=st.integers(1, 100),
    K=st.integers(1, 50),
    transposed=st.booleans(),
    accumulate=st.booleans(),
    bias=st.booleans(),
    relu=st.booleans(),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**16),
)
def test_kernel_product_equals_mm(M, W, K, transposed, accumulate, bias, relu, dtype, seed):
    """The kernel's product (the AVX-512 or AVX2 micro-kernel in float32 where built, at::mm otherwise)
    against a float64 torch.mm: every tile shape, masked tail, operand stride and epilogue."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    A = rand(K, M).T if transposed else rand(M, K)  # a transposed view: any strides for A
    B, C0, b = rand(K, W), rand(M, W), rand(W)
    expected = A @ B + (C0 if accumulate else 0) + (b if bias else 0)
    if relu:
        expected = expected.clamp_min(0)
    C = C0.to(dtype)
    Ad = A.to(dtype) if not transposed else A.T.contiguous().to(dtype).T
    KERNEL.gemm(C, Ad, B.to(dtype), accumulate, b.to(dtype) if bias else None, relu)
    scale = (A.abs() @ B.abs()).max() + C0.abs().max() + 1
    tol = (1e-5 if dtype == torch.float32 else 1e-12) * scale
    assert (C.double() - expected).abs().max() <= tol


@needs_kernel
@pytest.mark.parametrize("W", [1023, 1024, 1025, 2100, 3100])
def test_kernel_product_of_wide_outputs_equals_mm(W):
    """Outputs wider than the micro-kernel driver's column blocks (slabs of 1024 columns)."""
    g = torch.Generator().manual_seed(W)
    A, B = torch.randn(29, 7, generator=g), torch.randn(7, W, generator=g)
    b = torch.randn(W, generator=g)
    C = torch.randn(29, W, generator=g)
    expected = (C.double() + A.double() @ B.double() + b.double()).clamp_min(0)
    KERNEL.gemm(C, A, B, True, b, True)
    assert (C.double() - expected).abs().max() <= 1e-4


@needs_kernel
@pytest.mark.parametrize("own_gemm", [True, False])
@settings(max_examples=25, deadline=None)
@given(
    hidden=st.integers(1, 52),
    layers=st.integers(1, 4),
    K=st.integers(1, 4),
    N=st.integers(1, 300),
    chunk=st.sampled_from([2048, 37, 100]),
    seed=st.integers(0, 2**16),
)
def test_fused_float32_matches_float64_reference(own_gemm, hidden, layers, K, N, chunk, seed):
    """float32, the production path, through the kernel's forward and backward: widths across
    the micro-kernel's 16/32/48-column tiles and point counts across its row tiles, against the
    per-model reference in float64; with the micro-kernel and with at::mm for the products."""
    skips = [layers - 1] if layers > 1 else []
    bank = bf.ModelBank(
        lambda: OccupancyColourField(hidden, layers, skip_layers=skips, fused=True),
        capacity=K,
        seed=seed,
    )
    bank.add(K)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in bank.leaves.values():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    x = torch.rand(K, N, 3, generator=g) * 2 - 1
    g_logit, g_rgb = torch.randn(K, N, 1, generator=g), torch.randn(K, N, 3, generator=g)
    names = list(bank.leaves)
    leaves = {n: p.detach().contiguous() for n, p in bank.leaves.items()}
    with bank._swapped(leaves):  # the field's own program, read from its modules
        stage, program, outputs = bank._template._program(x)
    dirs = [engine._expanded_directions(stage, K)]
    st = dict(
        base_frequency=[stage.base_frequency], groups=[list(stage.groups)], cosines=[stage.cosines]
    )
    weights = [layer.weight for layer in program]
    biases = [layer.bias for layer in program]
    sources = [list(layer.sources) for layer in program]
    acts = [layer.activation for layer in program]
    KERNEL.set_own_gemm(own_gemm)
    previous = KERNEL.set_chunk_rows(chunk)  # several chunks per task when N > chunk
    try:
        common = dict(weights=weights, biases=biases, sources=sources, activations=acts)
        outs = KERNEL.chain_forward(
            inputs=[x],
            returned=outputs,
            save=True,
            directions=dirs,
            variances=[None],
            counts=None,
            **common,
            **st,
        )
        grad_outs = [None] * len(program)
        grad_outs[outputs[0]], grad_outs[outputs[1]] = g_logit, g_rgb
        result = KERNEL.chain_backward(
            grad_outputs=grad_outs,
            inputs=[x],
            outputs=outs,
            input_grad=[False],
            directions=dirs,
            need_directions=[True],
            variances=[None],
            counts=None,
            **common,
            **st,
        )
    finally:
        KERNEL.set_own_gemm(True)
        KERNEL.set_chunk_rows(previous)
    L = len(program)  # the trunk's layers, its head, the colour layer, the colour output
    logit, rgb = outs[outputs[0]], outs[outputs[1]]
    hid = torch.stack(outs[:layers])
    by_param = {id(layer.weight): g for layer, g in zip(program, result[1 : 1 + L])}
    by_param.update({id(layer.bias): g for layer, g in zip(program, result[1 + L : 1 + 2 * L])})
    grads = [result[-1]] + [by_param[id(leaves[n])] for n in names[1:]]
    colour = outs[L - 2]

    def close(a, ref, what):
        err = (a.double() - ref).abs().max().item()
        assert err <= 2e-5 * (ref.abs().max().item() + 1), (what, err)

    for k in range(K):
        model = bank.export(k).double()
        masks = [(hid[i, k] > 0).double() for i in range(layers)]
        ref_logit, ref_rgb = reference(model, x[k].double(), masks, colour[k] > 0)
        close(logit[k], ref_logit, "logit")
        close(rgb[k], ref_rgb, "rgb")
        (ref_logit * g_logit[k]).sum().add((ref_rgb * g_rgb[k]).sum()).backward()
        for name, grad in zip(names, grads):
            close(grad[k], model.get_parameter(name).grad, name)


def test_kernel_variant_matches_the_cpu(monkeypatch):
    isa, flags = _backend._build_variant()
    capability = _backend._cpu_capability()
    if capability == "AVX512":
        assert isa == "avx512" and "-mavx512f" in flags
    elif capability == "AVX2":
        assert isa == "avx2" and {"-mavx2", "-mfma"} <= set(flags)
    else:
        assert isa == "portable" and flags == []
    if KERNEL is not None and "BATCHFIELD_ENGINE_ISA" not in os.environ:
        assert KERNEL.own_gemm_isa() == ("" if isa == "portable" else isa)
        assert KERNEL.own_gemm_available() == (isa != "portable")
    # a lesser instruction set can be asked for (the AVX2 kernel on an AVX-512 machine), more not
    monkeypatch.setenv("BATCHFIELD_ENGINE_ISA", "portable")
    assert _backend._build_variant() == ("portable", [])
    monkeypatch.setenv("BATCHFIELD_ENGINE_ISA", "avx9")
    with pytest.raises(ValueError, match="BATCHFIELD_ENGINE_ISA must be one of"):
        _backend._build_variant()
    if capability != "AVX512":
        monkeypatch.setenv("BATCHFIELD_ENGINE_ISA", "avx512")
        with pytest.raises(ValueError, match="asks for more than this CPU runs"):
            _backend._build_variant()


@needs_kernel
def test_fused_matches_layer_path_at_vmap_sizes_float32():
    """vMAP's sizes in float32 (K = 6, 120 rays x 10 samples): outputs and gradients agree."""
    banks = []
    for use in (True, False):
        bank = bf.ModelBank(lambda use=use: OccupancyColourField(fused=use), capacity=6, seed=3)
        bank.add(6)
        banks.append(bank)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(6, 120, 10, 3, generator=g) * 2 - 1
    target = torch.rand(6, 120, 10, 3, generator=g)
    outs = []
    for bank in banks:
        logit, rgb = bank(x)
        (torch.sigmoid(10 * logit).mean() + (rgb - target).abs().mean()).backward()
        outs.append((logit, rgb))
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    for name in banks[0].leaves:
        ga, gb = banks[0].leaves[name].grad, banks[1].leaves[name].grad
        assert (ga - gb).abs().max() <= 1e-4 * gb.abs().max() + 1e-9, name


@needs_kernel
@pytest.mark.parametrize("K", [1, 3])
def test_fewer_models_than_threads_split_rows(K):
    """With fewer models than threads each model's points are cut into row blocks whose weight
    gradients are summed: still the per-model reference (float64)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(max(4, threads))
    try:
        bank = bf.ModelBank(
            lambda: OccupancyColourField(16, fused=True), capacity=K, seed=1, dtype=torch.float64
        )
        bank.add(K)
        g = torch.Generator().manual_seed(2)
        x = torch.rand(K, 200, 7, 3, generator=g, dtype=torch.float64) * 2 - 1  # 1400 points
        logit, rgb = bank(x)
        up = torch.randn(rgb.shape, generator=g, dtype=torch.float64)
        (logit.sum() + (rgb * up).sum()).backward()
        for k in range(K):
            model = bank.export(k).double()
            ref_logit, ref_rgb = reference(model, x[k])
            torch.testing.assert_close(logit[k], ref_logit, rtol=1e-9, atol=1e-10)
            torch.testing.assert_close(rgb[k], ref_rgb, rtol=1e-9, atol=1e-10)
            (ref_logit.sum() + (ref_rgb * up[k]).sum()).backward()
            for name, p in model.named_parameters():
                torch.testing.assert_close(
                    bank.leaves[name].grad[k], p.grad, rtol=1e-8, atol=1e-9, msg=name
                )
    finally:
        torch.set_num_threads(threads)


def test_parameter_names_match_the_hand_composed_modules():
    field = OccupancyColourField(16, 3, skip_layers=(1,))
    enc = IcosahedralEncoding()
    dec = OccupancyColourMLP(enc.trunk_features, enc.colour_features, 16, 3, skip_layers=(1,))
    composed = {f"encoding.{k}": v.shape for k, v in enc.state_dict().items()}
    composed |= {f"decoder.{k}": v.shape for k, v in dec.state_dict().items()}
    assert {k: v.shape for k, v in field.state_dict().items()} == composed
    with pytest.raises(ValueError, match="fused must be"):
        OccupancyColourField(fused="yes")  # type: ignore[arg-type]


@needs_kernel
def test_layer_path_where_the_kernel_does_not_apply():
    bank = bf.ModelBank(lambda: OccupancyColourField(8, 2, skip_layers=(1,)), capacity=2, seed=0)
    bank.add(2)
    x = (torch.rand(2, 30, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1).requires_grad_()
    logit, _ = bank(x)
    logit.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    model = bank.export(0)  # one plain model: the layer path, same numbers
    ref, _ = reference(model, x[0].detach())
    torch.testing.assert_close(model(x[0].detach())[0], ref, rtol=1e-5, atol=1e-6)
    # normalisation by a per-model centre and scale is applied before the kernel
    g = torch.Generator().manual_seed(0)
    bank64 = bf.ModelBank(
        lambda: OccupancyColourField(8, 2, skip_layers=(1,)),
        capacity=2,
        seed=0,
        dtype=torch.float64,
    )
    bank64.add(2)
    x64 = torch.rand(2, 30, 3, generator=g, dtype=torch.float64) * 2 - 1
    centre = torch.rand(2, 3, generator=g, dtype=torch.float64)
    scale = torch.rand(2, 1, generator=g, dtype=torch.float64) + 1
    out, _ = bank64(x64 * scale.unsqueeze(1) + centre.unsqueeze(1), centre=centre, scale=scale)
    torch.testing.assert_close(out, bank64(x64)[0], rtol=1e-10, atol=1e-10)


def test_disabled_kernel_falls_back_or_raises(monkeypatch):
    monkeypatch.setenv("BATCHFIELD_FUSED", "0")
    assert fused_kernel() is None and "BATCHFIELD_FUSED" in fused_kernel_error()
    monkeypatch.setattr(OccupancyColourField, "_warned", False, raising=False)
    bank = bf.ModelBank(OccupancyColourField, capacity=2, seed=0)
    bank.add(2)
    with pytest.warns(RuntimeWarning, match="layer path"):
        logit, rgb = bank(torch.rand(2, 5, 3))
    assert logit.shape == (2, 5, 1) and rgb.shape == (2, 5, 3)
    strict = bf.ModelBank(lambda: OccupancyColourField(fused=True), capacity=1, seed=0)
    strict.add(1)
    with pytest.raises(RuntimeError, match=r"fused=True.*BATCHFIELD_FUSED=0"):
        strict(torch.rand(1, 5, 3))


@needs_kernel
def test_dtype_mismatch_is_named():
    bank = bf.ModelBank(OccupancyColourField, capacity=1, seed=0)
    bank.add(1)
    with pytest.raises(ValueError, match="dtype"):
        bank(torch.rand(1, 5, 3, dtype=torch.float64))


def test_build_failure_is_reported(monkeypatch, tmp_path):
    monkeypatch.setattr(_backend, "_tried", False)
    monkeypatch.setattr(_backend, "_kernel", None)
    monkeypatch.setattr(_backend, "_error", None)
    monkeypatch.setattr(_backend, "_SOURCE", tmp_path / "missing.cpp")
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "ext"))
    assert fused_kernel() is None
    assert fused_kernel_error()


@settings(max_examples=40, deadline=None)
@given(
    hidden=st.integers(1, 12),
    layers=st.integers(1, 4),
    skip=st.booleans(),
    K=st.integers(1, 4),
    factors=st.lists(st.floats(0.2, 8.0), min_size=4, max_size=4),
    seed=st.integers(0, 2**16),
)
def test_rescale_inputs_keeps_every_field_where_it_was(hidden, layers, skip, K, factors, seed):
    """After ``rescale_inputs_(weights, a)`` each model at ``x / a`` equals itself before at
    ``x``: for a bank's stack with per-model factors (the bank's own aliases changed in place),
    checked per model against the plain reference, and for a single module."""
    torch.manual_seed(seed)
    skips = (1,) if skip and layers > 1 else ()
    make = lambda: OccupancyColourField(hidden, layers, skip_layers=skips)  # noqa: E731
    bank = bf.ModelBank(make, capacity=K, seed=seed)
    bank.add(K)
    x = torch.rand(K, 7, 3, dtype=torch.float64) - 0.5
    before = [reference(bank.export(i).double(), x[i]) for i in range(K)]
    a = torch.tensor(factors[:K])
    bank.export(0).rescale_inputs_(bank.params.flatten_keys("."), a)
    for i in range(K):
        after = reference(bank.export(i).double(), x[i] / a[i].double())
        torch.testing.assert_close(after[0], before[i][0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(after[1], before[i][1], rtol=1e-5, atol=1e-5)
    one = make().double()
    ref = reference(one, x[0])
    one.rescale_inputs_(dict(one.named_parameters()), float(a[0]))
    torch.testing.assert_close(one(x[0] / float(a[0])), ref, rtol=1e-9, atol=1e-9)


def test_rescale_inputs_names_what_it_cannot_do():
    field = OccupancyColourField(8, 3)
    weights = dict(field.named_parameters())
    with pytest.raises(ValueError, match="factor must be a finite number > 0"):
        field.rescale_inputs_(weights, 0.0)
    with pytest.raises(ValueError, match="factor must be a finite number > 0"):
        field.rescale_inputs_(weights, float("nan"))
    with pytest.raises(ValueError, match=r"factor has shape \(2,\)"):
        field.rescale_inputs_(weights, torch.tensor([1.0, 2.0]))
    frozen = OccupancyColourField(8, 3, trainable_directions=False)
    with pytest.raises(ValueError, match=r"no 'encoding\.directions'"):
        frozen.rescale_inputs_(dict(frozen.named_parameters()), 2.0)


def test_rescale_inputs_checks_everything_before_changing_a_weight():
    bank = bf.ModelBank(lambda: OccupancyColourField(8, 3), capacity=2, seed=0)
    bank.add(2)
    before = {k: v.clone() for k, v in bank.params.flatten_keys(".").items()}
    weights = dict(bank.params.flatten_keys(".").items())
    weights["decoder.trunk.layers.2.weight"] = weights["decoder.trunk.layers.2.weight"][0]
    with pytest.raises(ValueError, match=r"decoder\.trunk\.layers\.2\.weight has shape"):
        bank.export(0).rescale_inputs_(weights, torch.tensor([2.0, 3.0]))
    for k, v in bank.params.flatten_keys(".").items():
        assert torch.equal(v, before[k]), f"{k} changed by a rejected call"


def test_a_killed_build_never_blocks_the_next(tmp_path):
    """The build lock is an ``flock``, released by the OS when its holder dies: a process killed
    (SIGKILL) while holding it blocks nobody, and the ``lock`` file torch's own build leaves
    behind is removed by the next holder."""
    import signal
    import subprocess
    import sys
    import time

    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, sys, time; h = open(sys.argv[1], 'a+'); "
            "fcntl.flock(h, fcntl.LOCK_EX); print('held', flush=True); time.sleep(600)",
            str(tmp_path / "build.lock"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    (tmp_path / "lock").touch()  # what torch's FileBaton leaves when its build is killed
    entered = []

    def enter():
        with _backend._exclusive(tmp_path):
            entered.append(time.monotonic())

    import threading

    thread = threading.Thread(target=enter)
    thread.start()
    time.sleep(0.5)
    assert not entered, "the lock of a live holder was not respected"
    killed = time.monotonic()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    thread.join(timeout=10)
    assert entered and entered[0] - killed < 5, "a killed holder still blocked the build"
    assert not (tmp_path / "lock").exists()


def test_the_build_key_follows_what_the_binary_depends_on(monkeypatch):
    """Two environments with another torch, other flags or another source get other folders."""
    key = _backend.build_key("avx2", ["-mavx2", "-mfma"])
    assert key == _backend.build_key("avx2", ["-mavx2", "-mfma"]) and len(key) == 12
    assert key != _backend.build_key("avx512", ["-mavx512f"])
    monkeypatch.setattr(torch, "__version__", "0.0.0")
    assert key != _backend.build_key("avx2", ["-mavx2", "-mfma"])


def test_the_build_directory_follows_torch_extensions_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    assert _backend.build_directory("batchfield_engine") == tmp_path / "batchfield_engine"
    monkeypatch.delenv("TORCH_EXTENSIONS_DIR")
    default = _backend.build_directory("batchfield_engine")
    assert default.name == "batchfield_engine" and default.parent.name.endswith("_cpu")
