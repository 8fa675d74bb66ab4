"""Occupancy rendering against a per-ray Python loop; stability and gradient checks."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from batchfield.render import (
    composite_fields,
    occupancy_from_logits,
    render_rays,
    termination_weights,
    termination_weights_from_logits,
)

seeds = st.integers(0, 2**31 - 1)


def loop_reference(occ, depths, colours):
    """Per-ray Python loop of the paper's eq. 3 and the depth variance."""
    out_w = torch.zeros_like(occ)
    flat_o = occ.reshape(-1, occ.shape[-1])
    flat_d = depths.reshape(-1, occ.shape[-1])
    flat_c = colours.reshape(-1, occ.shape[-1], colours.shape[-1])
    ws, op, dp, var, col = [], [], [], [], []
    for o, d, c in zip(flat_o.tolist(), flat_d.tolist(), flat_c.tolist()):
        free, w = 1.0, []
        for oi in o:
            w.append(oi * free)
            free *= 1.0 - oi
        D = sum(wi * di for wi, di in zip(w, d))
        ws.append(w)
        op.append(sum(w))
        dp.append(D)
        var.append(sum(wi * (di - D) ** 2 for wi, di in zip(w, d)))
        col.append([sum(wi * ci[k] for wi, ci in zip(w, c)) for k in range(len(c[0]))])
    shape = occ.shape[:-1]
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    return (
        t(ws).reshape(out_w.shape),
        t(op).reshape(shape),
        t(dp).reshape(shape),
        t(var).reshape(shape),
        t(col).reshape(*shape, colours.shape[-1]),
    )


@given(shape=st.lists(st.integers(1, 4), min_size=1, max_size=2), S=st.integers(1, 12), seed=seeds)
def test_rendering_matches_per_ray_loop(shape, S, seed):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(*shape, S, generator=g, dtype=torch.float64) * 0.3
    occ = occupancy_from_logits(logits)
    depths = torch.sort(torch.rand(*shape, S, generator=g, dtype=torch.float64) * 5, dim=-1).values
    colours = torch.rand(*shape, S, 3, generator=g, dtype=torch.float64)
    w = termination_weights(occ)
    out = render_rays(w, depths, colours)
    ref_w, ref_o, ref_d, ref_v, ref_c = loop_reference(occ, depths, colours)
    for got, want in (
        (w, ref_w),
        (out.opacity, ref_o),
        (out.depth, ref_d),
        (out.depth_variance, ref_v),
        (out.colour, ref_c),
    ):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(termination_weights_from_logits(logits), w, rtol=1e-10, atol=1e-12)
    assert (w >= 0).all() and (out.opacity <= 1 + 1e-12).all()


def test_saturated_and_long_rays_stay_finite():
    logits = (
        torch.cat([torch.full((1, 500), 50.0), torch.full((1, 500), -50.0)], dim=1)
        .double()
        .requires_grad_(True)
    )
    logits = logits.detach().requires_grad_(True)
    w = termination_weights_from_logits(logits)
    depths = torch.linspace(0.1, 8, 1000, dtype=torch.float64).unsqueeze(0)
    out = render_rays(w, depths)
    (out.depth + out.opacity + out.depth_variance).sum().backward()
    assert torch.isfinite(w).all() and torch.isfinite(logits.grad).all()
    assert abs(out.opacity.item() - 1) < 1e-12 and abs(out.depth.item() - 0.1) < 1e-12
    # the occupancy form with exact 0/1 occupancies also has finite gradients
    occ = torch.tensor([[0.0, 1.0, 1.0, 0.0, 1.0]], dtype=torch.float64, requires_grad=True)
    termination_weights(occ).sum().backward()
    assert torch.isfinite(occ.grad).all()


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(0)
    logits = (torch.randn(2, 3, 6, generator=g, dtype=torch.float64) * 0.2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: termination_weights_from_logits(x), (logits,))
    occ = torch.rand(2, 3, 6, generator=g, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(termination_weights, (occ,))
    depths = torch.rand(2, 3, 6, generator=g, dtype=torch.float64).requires_grad_(True)
    colours = torch.rand(2, 3, 6, 3, generator=g, dtype=torch.float64).requires_grad_(True)

    def f(o, d, c):
        out = render_rays(termination_weights(o), d, c)
        return out.opacity, out.depth, out.depth_variance, out.colour

    assert torch.autograd.gradcheck(f, (occ, depths, colours))


def test_bad_inputs():
    with pytest.raises(ValueError, match="same shape"):
        render_rays(torch.rand(3, 4), torch.rand(3, 5))
    with pytest.raises(ValueError, match=r"\[\.\.\., S, C\]"):
        render_rays(torch.rand(3, 4), torch.rand(3, 4), torch.rand(3, 5, 3))
    with pytest.raises(ValueError, match="sample dimension"):
        termination_weights(torch.tensor(0.5))


def composite_loop(depth, opacity, colour, hit, mode, threshold):
    K, R = depth.shape
    out = []
    for r in range(R):
        fields = [k for k in range(K) if hit[k, r]]
        if mode == "hard":
            ok = [k for k in fields if opacity[k, r] >= threshold]
            if not ok:
                out.append((0.0, 0.0, [0.0] * colour.shape[-1], -1, {}))
                continue
            k = min(ok, key=lambda k: (depth[k, r].item(), k))
            out.append((depth[k, r].item(), opacity[k, r].item(), colour[k, r].tolist(), k, {}))
        else:
            fields.sort(key=lambda k: depth[k, r].item())
            free, d, o, c, contrib = 1.0, 0.0, 0.0, [0.0] * colour.shape[-1], {}
            for k in fields:
                w = opacity[k, r].item() * free
                d += w * depth[k, r].item()
                o += w
                c = [ci + w * x for ci, x in zip(c, colour[k, r].tolist())]
                contrib[k] = w
                free *= 1.0 - opacity[k, r].item()
            front = max(contrib, key=contrib.get) if contrib and o > 0 else -1
            out.append((d, o, c, front, contrib))
    return out


@pytest.mark.parametrize("mode", ["hard", "soft"])
@given(K=st.integers(1, 5), R=st.integers(1, 10), seed=seeds, threshold=st.floats(0.1, 0.9))
def test_composite_matches_per_ray_loop(mode, K, R, seed, threshold):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(K, R, generator=g, dtype=torch.float64) * 5
    opacity = torch.rand(K, R, generator=g, dtype=torch.float64)
    colour = torch.rand(K, R, 3, generator=g, dtype=torch.float64)
    hit = torch.rand(K, R, generator=g) < 0.7
    out = composite_fields(depth, opacity, colour, hit=hit, mode=mode, threshold=threshold)
    ref = composite_loop(depth, opacity, colour, hit, mode, threshold)
    for r, (d, o, c, front, contrib) in enumerate(ref):
        assert abs(out.depth[r].item() - d) < 1e-12 and abs(out.opacity[r].item() - o) < 1e-12
        assert max(abs(a - b) for a, b in zip(out.colour[r].tolist(), c)) < 1e-12
        if front == -1 or mode == "hard":
            assert out.front[r].item() == front
        else:  # the field contributing most (ties may pick either)
            assert abs(contrib[out.front[r].item()] - max(contrib.values())) < 1e-12


def test_composite_bad_inputs():
    with pytest.raises(ValueError, match=r"\[K, R\]"):
        composite_fields(torch.rand(3), torch.rand(3))
    with pytest.raises(ValueError, match="mode"):
        composite_fields(torch.rand(2, 3), torch.rand(2, 3), mode="max")
    with pytest.raises(ValueError, match="hit must be"):
        composite_fields(torch.rand(2, 3), torch.rand(2, 3), hit=torch.ones(2, 3))


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_scene_rendering_pipeline_with_boxes(mode):
    """Two sphere fields, each rendered only inside its own box, composited along shared rays:
    the front field and the scene depth match the analytic ray–sphere intersection."""
    from batchfield.rays import ray_obb_intersect
    from batchfield.sampling import stratified_samples

    centres = torch.tensor([[0.0, 0.0, 3.0], [0.3, 0.0, 5.0]], dtype=torch.float64)
    radius = 0.5
    pose = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    pose[:, :3, 3] = centres
    half = torch.full((2, 3), 0.6, dtype=torch.float64)
    u = torch.linspace(-0.25, 0.25, 41, dtype=torch.float64)
    dirs = torch.stack(
        [u, torch.zeros_like(u), torch.ones_like(u)], -1
    )  # z-depth rays from the origin
    origins = torch.zeros_like(dirs)
    near, far, hit = ray_obb_intersect(origins, dirs, pose, half)  # [2, R]
    t = stratified_samples(near, far, 400, jitter=False)  # [2, R, 400] inside each box only
    points = origins.unsqueeze(0).unsqueeze(2) + t.unsqueeze(-1) * dirs.unsqueeze(0).unsqueeze(2)
    logits = (radius - (points - centres.view(2, 1, 1, 3)).norm(dim=-1)) * 200  # sharp occupancy
    weights = termination_weights_from_logits(logits) * hit.unsqueeze(-1)
    colour = torch.zeros(2, *t.shape[1:], 3, dtype=torch.float64)
    colour[0, ..., 0], colour[1, ..., 1] = 1.0, 1.0  # field 0 red, field 1 green
    per_field = render_rays(weights, t, colour)
    scene = composite_fields(
        per_field.depth, per_field.opacity, per_field.colour, hit=hit, mode=mode
    )

    def first_hit(c):  # analytic z-depth parameter of the first ray-sphere intersection
        a = (dirs * dirs).sum(-1)
        b = -2 * (dirs * c).sum(-1)
        q = (c * c).sum() - radius**2
        disc = b * b - 4 * a * q
        return torch.where(
            disc >= 0, (-b - disc.clamp_min(0).sqrt()) / (2 * a), torch.full_like(a, float("inf"))
        )

    t0, t1 = first_hit(centres[0]), first_hit(centres[1])
    expected_front = torch.where(torch.isfinite(t0), 0, torch.where(torch.isfinite(t1), 1, -1))
    clear = ((t0 - t1).abs() > 0.05) & (torch.isfinite(t0) | torch.isfinite(t1))
    # rays grazing a sphere's rim are soft in both modes: judge the opaque ones
    solid = clear & (scene.opacity > 0.99)
    assert solid.sum() >= 20
    assert torch.equal(scene.front[solid], expected_front[solid])
    expected_depth = torch.where(expected_front == 0, t0, t1)
    assert (scene.depth[solid] - expected_depth[solid]).abs().max() < 0.02
    assert (scene.colour[solid][expected_front[solid] == 0][:, 0] > 0.99).all()
    misses = ~(torch.isfinite(t0) | torch.isfinite(t1)) & ~hit.any(0)
    assert (scene.front[misses] == -1).all()
