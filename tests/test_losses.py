"""vMAP losses: per-model reduction (each model's gradient as if trained alone) and a loop reference."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from batchfield.losses import OTHER, THIS, UNKNOWN, masked_mean, vmap_loss


@st.composite
def loss_case(draw):
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    K, R = draw(st.integers(1, 5)), draw(st.integers(1, 20))
    f = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    state = torch.randint(0, 3, (K, R), generator=g)
    if draw(st.booleans()):
        state[0] = OTHER  # a model without own pixels
    target_depth = torch.where(f(K, R) < 0.2, torch.zeros(K, R, dtype=torch.float64), f(K, R) * 4)
    return dict(
        depth=(f(K, R) * 4).requires_grad_(True),
        colour=f(K, R, 3).requires_grad_(True),
        opacity=f(K, R).requires_grad_(True),
        target_depth=target_depth,
        target_colour=f(K, R, 3),
        state=state,
        depth_variance=f(K, R) * 0.1,
    )


def loop_reference(c, k, use_var):
    """Model k's loss terms from a plain loop over its rays."""
    c = {name: t.detach() for name, t in c.items()}
    d_sum = d_n = c_sum = c_n = o_sum = o_n = 0.0
    for r in range(c["state"].shape[1]):
        s = int(c["state"][k, r])
        td = float(c["target_depth"][k, r])
        if td > 0 and s in (THIS, UNKNOWN):
            err = abs(float(c["depth"][k, r]) - td)
            if use_var:
                err /= float(c["depth_variance"][k, r]) ** 0.5 + 1e-4
            d_sum, d_n = d_sum + err, d_n + 1
        if s == THIS:
            c_sum += float((c["colour"][k, r] - c["target_colour"][k, r]).abs().mean())
            c_n += 1
        if s != UNKNOWN:
            o_sum += abs(float(c["opacity"][k, r]) - (1.0 if s == THIS else 0.0))
            o_n += 1
    return d_sum / max(d_n, 1), c_sum / max(c_n, 1), o_sum / max(o_n, 1)


@pytest.mark.parametrize("use_var", [True, False])
@given(case=loss_case())
def test_losses_match_loop_and_per_model_training(case, use_var):
    kwargs = {"depth_variance": case["depth_variance"]} if use_var else {}
    args = [
        case[k] for k in ("depth", "colour", "opacity", "target_depth", "target_colour", "state")
    ]
    out = vmap_loss(*args, **kwargs)
    K = case["state"].shape[0]
    for k in range(K):
        d, c, o = loop_reference(case, k, use_var)
        assert (
            abs(out.depth[k].item() - d) < 1e-9
            and abs(out.colour[k].item() - c) < 1e-9
            and abs(out.occupancy[k].item() - o) < 1e-9
        )
    assert torch.isfinite(out.total)
    grads = torch.autograd.grad(out.total, args[:3])
    for k in range(K):
        alone = [a[k : k + 1].detach().clone().requires_grad_(a.requires_grad) for a in args]
        kw = {"depth_variance": case["depth_variance"][k : k + 1]} if use_var else {}
        single = vmap_loss(*alone, **kw)
        single_grads = torch.autograd.grad(single.total, alone[:3])
        for g_all, g_one in zip(grads, single_grads):
            torch.testing.assert_close(g_all[k : k + 1], g_one, rtol=1e-12, atol=1e-12)


def test_masked_mean_empty_rows_are_zero():
    v = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    m = masked_mean(v, torch.tensor([[False, False], [True, False]]))
    assert m.tolist() == [0.0, 3.0]
    m.sum().backward()
    assert torch.isfinite(v.grad).all()


def test_bad_inputs():
    z = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="target_depth must be"):
        vmap_loss(
            z,
            torch.zeros(2, 3, 3),
            z,
            torch.zeros(6),
            torch.zeros(2, 3, 3),
            torch.zeros(2, 3, dtype=torch.long),
        )
    with pytest.raises(ValueError, match="colour has shape"):
        vmap_loss(
            z, torch.zeros(2, 3), z, z, torch.zeros(2, 3, 3), torch.zeros(2, 3, dtype=torch.long)
        )
    with pytest.raises(ValueError, match="integer tensor"):
        vmap_loss(z, torch.zeros(2, 3, 3), z, z, torch.zeros(2, 3, 3), z)
