"""Stacked layers: batched forward and gradients equal independent plain nn.Linear models."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

import batchfield as bf
from batchfield.nn import INITS, OccupancyColourMLP, StackedLinear, StackedMLP, get_activation
from reference import ReferenceMLP, linear_from


def _stacked_linear_case(K, in_widths, out_f, bias, N, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    in_f = sum(in_widths)
    W = torch.randn(K, out_f, in_f, generator=g, dtype=dtype, requires_grad=True)
    b = torch.randn(K, out_f, generator=g, dtype=dtype, requires_grad=True) if bias else None
    xs = [torch.randn(K, N, w, generator=g, dtype=dtype, requires_grad=True) for w in in_widths]
    return W, b, xs


@given(
    K=st.integers(1, 6),
    in_widths=st.lists(st.integers(1, 9), min_size=1, max_size=3),
    out_f=st.integers(1, 8),
    bias=st.booleans(),
    N=st.integers(1, 17),
    seed=st.integers(0, 2**31 - 1),
)
def test_stacked_linear_equals_independent_linears(K, in_widths, out_f, bias, N, seed):
    dtype = torch.float64
    W, b, xs = _stacked_linear_case(K, in_widths, out_f, bias, N, dtype, seed)
    layer = StackedLinear(sum(in_widths), out_f, bias=bias, dtype=dtype)
    params = {"weight": W} | ({"bias": b} if bias else {})
    out = torch.func.functional_call(layer, params, tuple(xs))
    assert out.shape == (K, N, out_f)
    upstream = torch.randn_like(out)
    grads = torch.autograd.grad(out, [W, *xs] + ([b] if bias else []), upstream)

    for k in range(K):
        ref = linear_from(W[k].detach(), b[k].detach() if bias else None)
        xk = [x[k].detach().clone().requires_grad_(True) for x in xs]
        ref_out = ref(torch.cat(xk, -1))
        torch.testing.assert_close(out[k], ref_out, rtol=1e-12, atol=1e-12)
        ref_out.backward(upstream[k])
        torch.testing.assert_close(grads[0][k], ref.weight.grad, rtol=1e-12, atol=1e-12)
        for j, x in enumerate(xk):
            torch.testing.assert_close(grads[1 + j][k], x.grad, rtol=1e-12, atol=1e-12)
        if bias:
            torch.testing.assert_close(grads[-1][k], ref.bias.grad, rtol=1e-12, atol=1e-12)


def test_stacked_linear_extra_middle_dims():
    layer = StackedLinear(4, 3)
    W, b = torch.randn(2, 3, 4), torch.randn(2, 3)
    x = torch.randn(2, 5, 6, 4)
    out = torch.func.functional_call(layer, {"weight": W, "bias": b}, (x,))
    assert out.shape == (2, 5, 6, 3)
    torch.testing.assert_close(out[1], x[1] @ W[1].T + b[1])


@pytest.mark.parametrize("init", sorted(INITS))
def test_init_matches_nn_linear_with_same_scheme(init):
    torch.manual_seed(123)
    ours = StackedLinear(7, 5, init=init)
    torch.manual_seed(123)
    ref = nn.Linear(7, 5)
    with torch.no_grad():
        if init.startswith("xavier_normal"):
            nn.init.xavier_normal_(ref.weight)
        elif init.startswith("xavier_uniform"):
            nn.init.xavier_uniform_(ref.weight)
        elif init.startswith("kaiming_normal"):
            nn.init.kaiming_normal_(ref.weight, nonlinearity="relu")
        if init.endswith("zero_bias"):
            nn.init.zeros_(ref.bias)
    assert torch.equal(ours.weight, ref.weight)
    assert torch.equal(ours.bias, ref.bias)


def test_xavier_normal_statistics():
    torch.manual_seed(0)
    layer = StackedLinear(400, 300, init="xavier_normal")
    expected = math.sqrt(2.0 / (400 + 300))
    assert abs(layer.weight.std().item() / expected - 1) < 0.02


def test_custom_init_callable():
    def ones(w, b):
        w.fill_(1.0)
        b.fill_(-1.0)

    layer = StackedLinear(3, 2, init=ones)
    assert torch.equal(layer(torch.ones(1, 3)), torch.full((1, 2), 2.0))


@given(
    K=st.integers(1, 5),
    in_f=st.integers(1, 8),
    hidden=st.integers(1, 12),
    num_layers=st.integers(1, 5),
    out_f=st.one_of(st.none(), st.integers(1, 4)),
    N=st.integers(1, 9),
    skip_seed=st.integers(0, 2**16),
    seed=st.integers(0, 2**31 - 1),
)
def test_stacked_mlp_equals_reference_mlps(K, in_f, hidden, num_layers, out_f, N, skip_seed, seed):
    dtype = torch.float64
    skips = tuple(i for i in range(1, num_layers) if (skip_seed >> i) & 1)
    torch.manual_seed(seed)
    mlp = StackedMLP(in_f, hidden, num_layers, out_f, skip_layers=skips).to(dtype)
    shapes = {n: p.shape for n, p in mlp.named_parameters()}
    g = torch.Generator().manual_seed(seed)
    params = {
        n: torch.randn(K, *s, generator=g, dtype=dtype, requires_grad=True)
        for n, s in shapes.items()
    }
    x = torch.randn(K, N, in_f, generator=g, dtype=dtype, requires_grad=True)
    out = torch.func.functional_call(mlp, params, (x,))
    upstream = torch.randn_like(out)
    names = list(params)
    grads = torch.autograd.grad(out, [params[n] for n in names] + [x], upstream)
    for k in range(K):
        ref = ReferenceMLP(
            {n: p[k].detach() for n, p in params.items()}, num_layers, skips, out_f is not None
        )
        xk = x[k].detach().clone().requires_grad_(True)
        ref_out = ref(xk)
        torch.testing.assert_close(out[k], ref_out, rtol=1e-10, atol=1e-10)
        ref_out.backward(upstream[k])
        ref_params = dict(ref.named_parameters())
        for j, n in enumerate(names):
            torch.testing.assert_close(grads[j][k], ref_params[n].grad, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(grads[-1][k], xk.grad, rtol=1e-10, atol=1e-10)


def test_occupancy_colour_mlp_matches_vmap_layout():
    torch.manual_seed(0)
    net = OccupancyColourMLP(87, 42, hidden_features=32)
    assert sum(p.numel() for p in net.parameters()) == 11_300
    assert [tuple(layer.weight.shape) for layer in net.trunk.layers] == [
        (32, 87),
        (32, 32),
        (32, 119),
        (32, 32),
    ]
    assert tuple(net.colour_hidden.weight.shape) == (32, 74)
    # reference written with torch.cat
    x, c = torch.randn(50, 87), torch.randn(50, 42)
    logit, rgb = net(x, c)
    h = x
    for i, layer in enumerate(net.trunk.layers):
        h = torch.relu(
            nn.functional.linear(torch.cat([h, x], -1) if i == 2 else h, layer.weight, layer.bias)
        )
    ref_logit = nn.functional.linear(h, net.trunk.head.weight, net.trunk.head.bias)
    hc = torch.relu(
        nn.functional.linear(
            torch.cat([h, c], -1), net.colour_hidden.weight, net.colour_hidden.bias
        )
    )
    ref_rgb = torch.sigmoid(nn.functional.linear(hc, net.colour_out.weight, net.colour_out.bias))
    torch.testing.assert_close(logit, ref_logit)
    torch.testing.assert_close(rgb, ref_rgb)
    assert ((rgb > 0) & (rgb < 1)).all()


def test_occupancy_colour_mlp_without_colour_features():
    net = OccupancyColourMLP(10, 0, hidden_features=8)
    logit, rgb = net(torch.randn(4, 10))
    assert logit.shape == (4, 1) and rgb.shape == (4, 3)


def test_bad_inputs_give_clear_errors():
    layer = StackedLinear(5, 2)
    with pytest.raises(ValueError, match="sum to 4, expected 5"):
        layer(torch.randn(3, 4))
    with pytest.raises(ValueError, match="every input must be"):
        torch.func.functional_call(
            layer,
            {"weight": torch.randn(2, 2, 5), "bias": torch.randn(2, 2)},
            (torch.randn(3, 4, 5),),
        )
    with pytest.raises(ValueError, match="unknown init"):
        StackedLinear(2, 2, init="glorot")
    with pytest.raises(ValueError, match="skip_layers"):
        StackedMLP(3, 4, num_layers=2, skip_layers=(0,))
    with pytest.raises(ValueError, match="positive int"):
        StackedMLP(3, 0, num_layers=2)
    with pytest.raises(ValueError, match="unknown activation"):
        get_activation("swish2")
    with pytest.raises(ValueError, match="colour_input"):
        OccupancyColourMLP(4, 2, hidden_features=4)(torch.randn(3, 4))


def test_stacked_modules_accept_extra_middle_dims():
    torch.manual_seed(0)
    net = OccupancyColourMLP(7, 4, hidden_features=8).double()
    params = {
        n: torch.randn(3, *p.shape, dtype=torch.float64, requires_grad=True)
        for n, p in net.named_parameters()
    }
    x = torch.randn(3, 5, 2, 7, dtype=torch.float64, requires_grad=True)
    c = torch.randn(3, 5, 2, 4, dtype=torch.float64)
    logit, rgb = torch.func.functional_call(net, params, (x, c))
    assert logit.shape == (3, 5, 2, 1) and rgb.shape == (3, 5, 2, 3)
    flat_logit, flat_rgb = torch.func.functional_call(
        net, params, (x.reshape(3, 10, 7), c.reshape(3, 10, 4))
    )
    torch.testing.assert_close(logit.reshape(3, 10, 1), flat_logit)
    torch.testing.assert_close(rgb.reshape(3, 10, 3), flat_rgb)
    (g4,) = torch.autograd.grad(logit.sum() + rgb.sum(), x)
    (g3,) = torch.autograd.grad(flat_logit.sum() + flat_rgb.sum(), x)
    torch.testing.assert_close(g4, g3)
    with pytest.raises(ValueError, match="leading shape"):
        torch.func.functional_call(
            net.trunk,
            {k[6:]: v for k, v in params.items() if k.startswith("trunk.")},
            (x[..., :3], x[:, :4, :, 3:]),
        )


def test_parallel_feeds_a_view_dependent_field_and_names_bad_calls():
    """Chain(Parallel(position encoding, direction encoding), OccupancyColourMLP): NeRF's and
    KiloNeRF's view-dependent field. In a bank it runs in the engine (one stage per input) and
    equals each slot's plain module; keywords normalise the position only."""
    from batchfield.encoding import FrequencyEncoding
    from batchfield.nn import Chain, OccupancyColourMLP, Parallel

    field = lambda: Chain(  # noqa: E731
        Parallel(FrequencyEncoding(4, base=1.0), FrequencyEncoding(2, base=1.0)),
        OccupancyColourMLP(27, 15, 16, 3),
    )
    bank = bf.ModelBank(field, seed=0, dtype=torch.float64)
    bank.add(3)
    x, d = torch.rand(3, 20, 3, dtype=torch.float64), torch.rand(3, 20, 3, dtype=torch.float64)
    centre = torch.rand(3, 3, dtype=torch.float64)
    sigma, rgb = bank(x, d, centre=centre)
    if bf.fused.fused_kernel() is not None:
        assert type(sigma.grad_fn).__name__ == "_ProgramBackward"
    for k in range(3):
        ref_sigma, ref_rgb = bank.export(k)(x[k], d[k], centre=centre[k])
        torch.testing.assert_close(sigma[k], ref_sigma)
        torch.testing.assert_close(rgb[k], ref_rgb)
    names = [n for n, _ in field().named_parameters()]
    assert names[0] == "1.trunk.layers.0.weight"
    with pytest.raises(ValueError, match="Parallel of 2 members takes 2 inputs"):
        field()(x[0])
    with pytest.raises(ValueError, match=r"member 1 \(Linear\) has parameters"):
        Parallel(FrequencyEncoding(2), torch.nn.Linear(3, 3))
    with pytest.raises(ValueError, match="at least one"):
        Parallel()
