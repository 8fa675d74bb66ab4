"""The engine's float32 Fourier stage is as accurate as torch's float32 encoding at every band.

The stage's bands are read back exactly through an identity layer (a product with the identity
adds zeros to one exact product), and compared with the float64 encoding of the same float32
points. A stage that built its higher bands from band 0 by the double-angle recursion doubled its
error with every band (band 15: ~2^15 ulp); each band must stay within 2x of torch.sin's error on
the same phases.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchfield as bf
from batchfield.encoding import frequency_encoding, integrated_encoding
from batchfield.engine import FourierStage, Layer, engine_unavailable, run_program
from batchfield.fused import fused_kernel

pytestmark = pytest.mark.skipif(fused_kernel() is None, reason="the engine is not built")


def _stage_bands(x: torch.Tensor, stage: FourierStage) -> torch.Tensor:
    """The stage's band piece of points ``x [K, N, D]``, read through an identity layer."""
    K = x.shape[0]
    width = stage.piece_widths(x.shape[-1])[1]
    eye = torch.eye(width, dtype=x.dtype).expand(K, width, width).contiguous()
    layers = [Layer(eye, None, (1,), 0)]
    assert engine_unavailable([x], layers, stage) is None
    (bands,) = run_program([x], layers, [0], stage)
    return bands


def _per_band_error(
    got: torch.Tensor, ref: torch.Tensor, bands: int, per_band: int
) -> torch.Tensor:
    err = (got.double() - ref).abs().reshape(-1, bands, per_band)
    return err.amax(dim=(0, 2))


def _exact_points(draw_seed: int, K: int, N: int, D: int, denominator: int) -> torch.Tensor:
    """Points on a grid of exactly representable values in [-1, 1] (cell centres and sizes of a
    KiloNeRF-style grid are such numbers)."""
    g = torch.Generator().manual_seed(draw_seed)
    ints = torch.randint(-denominator, denominator + 1, (K, N, D), generator=g)
    return ints.to(torch.float32) / denominator


@settings(max_examples=12, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    bands=st.integers(1, 16),
    base=st.sampled_from([1.0, math.pi]),
    denominator=st.sampled_from([8, 64, 1024, 2**14]),
    K=st.integers(1, 3),
)
def test_every_band_within_twice_torchs_float32_error(seed, bands, base, denominator, K):
    x = _exact_points(seed, K, 300, 3, denominator)
    stage = FourierStage(torch.eye(3), base, (0, bands), cosines=True)
    got = _stage_bands(x, stage)
    ref = frequency_encoding(x.double(), bands, base=base, include_input=False)
    torch32 = frequency_encoding(x, bands, base=base, include_input=False)
    mine = _per_band_error(got, ref, bands, 6)
    theirs = _per_band_error(torch32, ref, bands, 6)
    # a floor of a few float32 ulps of 1 where torch happens to be exact on these points
    bound = 2 * theirs + 2.5e-7
    assert (mine <= bound).all(), (
        f"bands whose error exceeds 2x torch float32's: "
        f"{[(b, float(m), float(t)) for b, (m, t) in enumerate(zip(mine, theirs)) if m > bound[b]]}"
    )


def test_sixteen_bands_on_kilonerf_cells_stay_at_torchs_error():
    """KiloNeRF's case: base 1, points normalised by exactly representable cell centres and
    sizes. The recursion's error at band 15 was ~1e-3; a direct evaluation stays at ~1e-7."""
    x = _exact_points(0, 4, 2048, 3, 2**12)
    stage = FourierStage(torch.eye(3), 1.0, (0, 16), cosines=True)
    got = _stage_bands(x, stage)
    ref = frequency_encoding(x.double(), 16, base=1.0, include_input=False)
    err = _per_band_error(got, ref, 16, 6)
    assert float(err.max()) < 3e-7, err


def test_the_damped_stage_is_as_accurate_as_the_integrated_encoding():
    """mip-NeRF's integrated encoding in the engine at 16 bands, small variances (so the high
    bands are not damped to zero), against float64 and torch float32."""
    x = _exact_points(1, 2, 1000, 3, 2**10)
    v = torch.full_like(x, 1e-12)
    stage = FourierStage(torch.eye(3), 1.0, (0, 16), cosines=True, variances=v)
    got = _stage_bands(x, stage)
    ref = integrated_encoding(x.double(), v.double(), 16, base=1.0, include_input=False)
    torch32 = integrated_encoding(x, v, 16, base=1.0, include_input=False)
    mine = _per_band_error(got, ref, 16, 6)
    theirs = _per_band_error(torch32, ref, 16, 6)
    assert (mine <= 2 * theirs + 2.5e-7).all(), (mine, theirs)


def test_a_bank_at_sixteen_bands_trains_like_per_model_torch_in_float32():
    """Batched = per-model in float32 at 16 bands: ten AdamW steps of a frequency-encoded field
    in a bank (engine) stay as close to one torch module per model as torch float32 stays to
    float64 (the recursion drifted by ~5e-3 after ten steps at 10 bands)."""
    torch.manual_seed(0)

    def factory():
        return bf.nn.Chain(
            bf.encoding.FrequencyEncoding(16, base=1.0),
            bf.nn.StackedMLP(3 * 33, 32, 3, 1),
        )

    K = 3
    bank = bf.ModelBank(factory, capacity=K, seed=5, lr=1e-2, weight_decay=0.0)
    bank.add(K)
    singles = [bank.export(k) for k in range(K)]
    doubles = [bank.export(k).double() for k in range(K)]
    opts = [torch.optim.AdamW(m.parameters(), lr=1e-2, weight_decay=0.0) for m in singles]
    optd = [torch.optim.AdamW(m.parameters(), lr=1e-2, weight_decay=0.0) for m in doubles]
    for step in range(10):
        x = _exact_points(100 + step, K, 256, 3, 2**10)
        target = torch.sin(7 * x.sum(-1, keepdim=True))
        bank.zero_grad()
        (bank(x) - target).square().mean(dim=(1, 2)).sum().backward()
        assert bank.step() == list(range(K))
        for k in range(K):
            for model, opt, wide in ((singles[k], opts[k], False), (doubles[k], optd[k], True)):
                opt.zero_grad()
                xs, ts = (x[k].double(), target[k].double()) if wide else (x[k], target[k])
                (model(xs) - ts).square().mean().backward()
                opt.step()
    for k in range(K):
        ref = dict(doubles[k].named_parameters())
        batched = dict(bank.export(k).named_parameters())
        for name, p in singles[k].named_parameters():
            torch_drift = float((p.detach().double() - ref[name].detach()).abs().max())
            bank_drift = float((batched[name].detach().double() - ref[name].detach()).abs().max())
            assert bank_drift <= 4 * torch_drift + 1e-6, (name, bank_drift, torch_drift)


def test_the_icosahedral_stage_is_as_accurate_as_torch():
    """vMAP's encoding (21 icosahedral axes, base π, sines only) at 6 and at 16 bands."""
    from batchfield.encoding import icosahedron_directions

    dirs = icosahedron_directions().to(torch.float32)
    x = torch.rand(2, 1500, 3, generator=torch.Generator().manual_seed(3)) * 2 - 1
    for bands in (6, 16):
        stage = FourierStage(dirs, math.pi, (0, bands), cosines=False)
        got = _stage_bands(x, stage)
        proj64 = x.double() @ dirs.double().T * math.pi
        ref = torch.cat([torch.sin(proj64 * 2.0**b) for b in range(bands)], -1)
        proj32 = x @ dirs.T
        torch32 = torch.cat([torch.sin(proj32 * (math.pi * 2.0**b)) for b in range(bands)], -1)
        mine = _per_band_error(got, ref, bands, 21)
        theirs = _per_band_error(torch32, ref, bands, 21)
        assert (mine <= 2 * theirs + 2.5e-7).all(), (bands, mine, theirs)
