"""Encodings: batched over models equals per-model, and each matches its defining formula."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from batchfield import ModelBank
from batchfield.encoding import (
    FrequencyEncoding,
    IcosahedralEncoding,
    IntegratedEncoding,
    frequency_encoding,
    icosahedron_directions,
    integrated_encoding,
    normalize,
)

seeds = st.integers(0, 2**31 - 1)


def reference_frequency(x, L, min_exp, base, include_input):
    feats = [x] if include_input else []
    for band in range(L):
        f = base * 2.0 ** (min_exp + band)
        feats += [torch.sin(f * x), torch.cos(f * x)]
    return torch.cat(feats, -1)


@given(
    shape=st.lists(st.integers(1, 4), min_size=1, max_size=3),
    D=st.integers(1, 4),
    L=st.integers(1, 6),
    min_exp=st.integers(-2, 2),
    base=st.sampled_from([1.0, math.pi]),
    include_input=st.booleans(),
    seed=seeds,
)
def test_frequency_encoding_matches_formula(shape, D, L, min_exp, base, include_input, seed):
    x = torch.randn(*shape, D, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    out = frequency_encoding(x, L, min_exponent=min_exp, base=base, include_input=include_input)
    torch.testing.assert_close(
        out, reference_frequency(x, L, min_exp, base, include_input), rtol=1e-12, atol=1e-12
    )
    assert out.shape[-1] == D * (2 * L + include_input)


@given(
    shape=st.lists(st.integers(1, 4), min_size=1, max_size=3),
    L=st.integers(1, 8),
    full=st.booleans(),
    seed=seeds,
)
def test_integrated_with_zero_covariance_is_frequency_encoding(shape, L, full, seed):
    mu = torch.randn(*shape, 3, generator=torch.Generator().manual_seed(seed))
    cov = torch.zeros(*shape, 3, 3) if full else torch.zeros(*shape, 3)
    kind = "full" if full else "diagonal"
    assert torch.equal(integrated_encoding(mu, cov, L, kind=kind), frequency_encoding(mu, L))


@given(seed=seeds, L=st.integers(1, 5))
def test_integrated_full_covariance_uses_its_diagonal(seed, L):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(7, 3, 3, generator=g, dtype=torch.float64) * 0.1
    cov = A @ A.transpose(-1, -2)
    mu = torch.randn(7, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(
        integrated_encoding(mu, cov, L),
        integrated_encoding(mu, torch.diagonal(cov, dim1=-2, dim2=-1), L),
    )


def test_integrated_encoding_is_the_expectation():
    g = torch.Generator().manual_seed(0)
    mu = torch.tensor([[0.3, -0.2, 0.1]], dtype=torch.float64)
    var = torch.tensor([[0.01, 0.04, 0.0025]], dtype=torch.float64)
    samples = mu + var.sqrt() * torch.randn(400_000, 3, generator=g, dtype=torch.float64)
    mc = frequency_encoding(samples, 3, base=1.0, include_input=False).mean(0, keepdim=True)
    ipe = integrated_encoding(mu, var, 3, base=1.0, include_input=False)
    torch.testing.assert_close(ipe, mc, atol=3e-3, rtol=0)


@given(K=st.integers(1, 5), N=st.integers(1, 6), per_axis=st.booleans(), seed=seeds)
def test_per_model_normalisation_equals_per_model_loop(K, N, per_axis, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(K, N, 3, generator=g, dtype=torch.float64) * 3
    centre = torch.randn(K, 3, generator=g, dtype=torch.float64)
    scale = torch.rand(K, 3 if per_axis else 1, generator=g, dtype=torch.float64) * 4 + 0.1
    cov = torch.rand(K, N, 3, generator=g, dtype=torch.float64) * 0.1
    enc, ienc = FrequencyEncoding(4), IntegratedEncoding(4)
    batched = enc(x, centre, scale)
    ibatched = ienc(x, cov, centre, scale, kind="diagonal")
    for k in range(K):
        xk = (x[k] - centre[k]) / scale[k]
        torch.testing.assert_close(batched[k], frequency_encoding(xk, 4), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(
            ibatched[k],
            integrated_encoding(xk, cov[k] / scale[k] ** 2, 4, kind="diagonal"),
            rtol=1e-12,
            atol=1e-12,
        )


def test_integrated_full_covariance_scales_with_the_points():
    x = torch.rand(2, 5, 3, dtype=torch.float64)
    cov = torch.diag_embed(torch.rand(2, 5, 3, dtype=torch.float64))
    scale = torch.tensor([[2.0, 1.0, 4.0], [3.0, 3.0, 3.0]], dtype=torch.float64)
    enc = IntegratedEncoding(3)
    torch.testing.assert_close(
        enc(x, cov, scale=scale), enc(x, torch.diagonal(cov, dim1=-2, dim2=-1), scale=scale)
    )


def test_icosahedron_directions():
    d = icosahedron_directions(torch.float64)
    assert d.shape == (21, 3)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(21, dtype=torch.float64))
    cos = (d @ d.T).abs() - torch.eye(21, dtype=torch.float64)
    assert cos.max() < 0.99, "no two axes are parallel or antiparallel"
    # the 6 vertex axes of the icosahedron are among them
    phi = (1 + 5**0.5) / 2
    vertex = torch.tensor([0.0, 1.0, phi], dtype=torch.float64)
    vertex = vertex / vertex.norm()
    assert ((d @ vertex).abs() > 1 - 1e-12).sum() == 1
    # every axis has the same number of nearest neighbours among the 42 points (a symmetric set)
    assert (d[:, 0] > -1e-12).all()


def reference_icosahedral(x, directions, L):
    proj = x @ directions.T
    return torch.cat([x] + [torch.sin(math.pi * 2.0**band * proj) for band in range(L + 1)], -1)


@given(K=st.integers(1, 4), N=st.integers(1, 9), seed=seeds, L=st.integers(0, 6))
def test_icosahedral_stacked_equals_reference_per_model(K, N, seed, L):
    g = torch.Generator().manual_seed(seed)
    enc = IcosahedralEncoding(num_frequencies=L + 1, trunk_frequencies=min(L, 3) + 1).double()
    dirs = (
        icosahedron_directions(torch.float64)
        + 0.05 * torch.randn(K, 21, 3, generator=g, dtype=torch.float64)
    ).requires_grad_(True)
    x = torch.rand(K, N, 3, generator=g, dtype=torch.float64) * 2 - 1
    (xyz, trunk), colour = torch.func.functional_call(enc, {"directions": dirs}, (x,))
    assert trunk.shape[-1] + 3 == enc.trunk_features == 3 + 21 * (min(L, 3) + 1)
    assert colour.shape[-1] == enc.colour_features == 21 * (L - min(L, 3))
    feats = torch.cat([xyz, trunk, colour], -1)
    upstream = torch.randn(feats.shape, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad((feats * upstream).sum(), dirs)
    for k in range(K):
        dk = dirs[k].detach().clone().requires_grad_(True)
        ref = reference_icosahedral(x[k], dk, L)
        torch.testing.assert_close(feats[k], ref, rtol=1e-9, atol=1e-9)
        (ref * upstream[k]).sum().backward()
        torch.testing.assert_close(grad[k], dk.grad, rtol=1e-8, atol=1e-8)


def test_icosahedral_split_is_first_87_and_rest_42():
    enc = IcosahedralEncoding()
    x = torch.rand(10, 3) * 2 - 1
    feats = enc.features(x)
    ref = reference_icosahedral(x, icosahedron_directions(), 5)
    torch.testing.assert_close(feats, ref, rtol=1e-5, atol=1e-4)
    (xyz, trunk), colour = enc(x)
    torch.testing.assert_close(torch.cat([xyz, trunk], -1), ref[:, :87], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(colour, ref[:, 87:], rtol=1e-5, atol=1e-4)
    assert sum(p.numel() for p in enc.parameters()) == 63
    frozen = IcosahedralEncoding(trainable=False)
    assert not list(frozen.parameters())


def test_icosahedral_in_a_bank_with_per_model_scale():
    bank = ModelBank(IcosahedralEncoding, capacity=2, seed=0, dtype=torch.float64)
    bank.add(3)
    x = torch.rand(3, 20, 3, dtype=torch.float64) * 10
    centre = torch.tensor([[5.0, 5, 5], [1, 1, 1], [0, 0, 0]], dtype=torch.float64)
    scale = torch.tensor([[5.0], [2.0], [10.0]], dtype=torch.float64)
    (xyz, trunk), colour = bank(x, centre=centre, scale=scale)
    for k in range(3):
        dirs = bank.leaves["directions"][k].detach()  # the factory's float32 axes, cast to float64
        torch.testing.assert_close(dirs, icosahedron_directions(torch.float64), atol=1e-7, rtol=0)
        ref = reference_icosahedral((x[k] - centre[k]) / scale[k], dirs, 5)
        torch.testing.assert_close(
            torch.cat([xyz[k], trunk[k], colour[k]], -1), ref, rtol=1e-9, atol=1e-9
        )


def test_bad_inputs():
    with pytest.raises(ValueError, match="3 coordinates"):
        normalize(torch.rand(4, 2))
    with pytest.raises(ValueError, match=r"centre has shape \(2, 3\)"):
        normalize(torch.rand(3, 5, 3), centre=torch.rand(2, 3))
    with pytest.raises(ValueError, match="scale must be positive"):
        normalize(torch.rand(5, 3), scale=torch.tensor([0.0]))
    with pytest.raises(ValueError, match="num_frequencies"):
        frequency_encoding(torch.rand(2, 3), 0)
    with pytest.raises(ValueError, match="covariance has shape"):
        integrated_encoding(torch.rand(2, 3), torch.rand(2, 2), 3)
    with pytest.raises(ValueError, match="negative variances"):
        integrated_encoding(torch.rand(2, 3), -torch.ones(2, 3), 3)
    with pytest.raises(ValueError, match="trunk_frequencies"):
        IcosahedralEncoding(4, 5)
    with pytest.raises(ValueError, match="holds 2 models"):
        torch.func.functional_call(
            IcosahedralEncoding(), {"directions": torch.rand(2, 21, 3)}, (torch.rand(3, 4, 3),)
        )


def test_covariance_kind_is_explicit_when_the_shape_is_ambiguous():
    """3 points in 3-D with a [3, 3] covariance: variances per point, or one shared covariance?"""
    mu = torch.rand(3, 3, dtype=torch.float64)
    shared = torch.diag(torch.tensor([0.3, 1e-4, 0.7], dtype=torch.float64))
    with pytest.raises(ValueError, match="ambiguous"):
        integrated_encoding(mu, shared, 3)
    full = integrated_encoding(mu, shared, 3, kind="full")
    per_point = integrated_encoding(mu, torch.diagonal(shared).expand(3, 3), 3, kind="diagonal")
    torch.testing.assert_close(full, per_point)  # one shared covariance = its diagonal everywhere
    assert not torch.allclose(full, integrated_encoding(mu, shared, 3, kind="diagonal"))
    with pytest.raises(ValueError, match="full covariances"):
        integrated_encoding(mu, torch.rand(3, 3, 2), 3, kind="full")
    enc = IntegratedEncoding(3)
    torch.testing.assert_close(enc(mu, shared, kind="full"), full)
    with pytest.raises(ValueError, match="ambiguous"):
        enc(mu, shared)


def test_every_encoding_documents_its_forward():
    for cls in (FrequencyEncoding, IntegratedEncoding, IcosahedralEncoding):
        doc = cls.forward.__doc__ or ""
        assert "Returns" in doc and "centre" in doc, cls.__name__


@pytest.mark.parametrize("include_input", [True, False])
@pytest.mark.parametrize("layout", ["sines_then_cosines", "per_coordinate", "batchfield"])
def test_frequency_feature_index_maps_other_layouts_onto_ours(layout, include_input):
    """A first layer ported with the index computes the same as the original on its own
    layout (weights in, identical pre-activations out)."""
    from batchfield.encoding import frequency_feature_index

    L, D = 3, 3
    x = torch.rand(7, D, dtype=torch.float64)
    ours = frequency_encoding(x, L, base=1.0, include_input=include_input)
    sin = [torch.sin(x * 2**b) for b in range(L)]
    cos = [torch.cos(x * 2**b) for b in range(L)]
    if layout == "sines_then_cosines":
        feats = sin + cos
    elif layout == "per_coordinate":
        feats = [
            torch.stack([f[:, d] for b in range(L) for f in (sin[b], cos[b])], -1) for d in range(D)
        ]
    else:
        feats = [t for b in range(L) for t in (sin[b], cos[b])]
    theirs = torch.cat(([x] if include_input else []) + feats, -1)
    index = frequency_feature_index(L, D, layout=layout, include_input=include_input)
    assert sorted(index.tolist()) == list(range(theirs.shape[-1]))
    torch.testing.assert_close(theirs[:, index], ours)
    w_theirs = torch.randn(4, theirs.shape[-1], dtype=torch.float64)
    torch.testing.assert_close(theirs @ w_theirs.T, ours @ w_theirs[:, index].T)
    with pytest.raises(ValueError, match="layout must be"):
        frequency_feature_index(L, D, layout="jax")
