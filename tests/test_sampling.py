"""Samplers: per-ray properties checked against a plain per-ray Python loop."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from batchfield.sampling import depth_guided_samples, stratified_samples, surface_samples

seeds = st.integers(0, 2**31 - 1)


@given(
    shape=st.lists(st.integers(1, 5), min_size=1, max_size=2),
    n=st.integers(1, 12),
    seed=seeds,
    zero=st.booleans(),
)
def test_stratified_one_sample_per_bin(shape, n, seed, zero):
    g = torch.Generator().manual_seed(seed)
    near = torch.rand(shape, generator=g, dtype=torch.float64) * 2
    far = near if zero else near + torch.rand(shape, generator=g, dtype=torch.float64) * 3
    t = stratified_samples(near, far, n, generator=g)
    assert t.shape == (*shape, n)
    assert torch.isfinite(t).all()
    assert (t.diff(dim=-1) >= 0).all()
    for idx in (
        torch.cartesian_prod(*[torch.arange(s) for s in shape]).view(-1, len(shape)).tolist()
    ):
        lo, hi = near[tuple(idx)].item(), far[tuple(idx)].item()
        width = (hi - lo) / n
        for i, ti in enumerate(t[tuple(idx)].tolist()):
            assert lo + i * width - 1e-12 <= ti <= lo + (i + 1) * width + 1e-12


def test_stratified_noise_and_centres():
    near, far = torch.tensor([1.0]), torch.tensor([3.0])
    assert torch.equal(
        stratified_samples(near, far, 2, noise=torch.tensor([[0.0, 1.0]])),
        torch.tensor([[1.0, 3.0]]),
    )
    assert torch.equal(stratified_samples(near, far, 2, jitter=False), torch.tensor([[1.5, 2.5]]))
    a = stratified_samples(near, far, 5, generator=torch.Generator().manual_seed(3))
    b = stratified_samples(near, far, 5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


@given(n=st.integers(1, 16), std=st.floats(0.0, 0.2), seed=seeds)
def test_surface_samples_clipped_and_sorted(n, std, seed):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(50, generator=g, dtype=torch.float64) * 4
    t = surface_samples(depth, n, std, generator=g)
    assert t.shape == (50, n) and torch.isfinite(t).all()
    assert ((t - depth.unsqueeze(-1)).abs() <= 3 * std + 1e-12).all()
    assert (t.diff(dim=-1) >= 0).all()


def test_surface_samples_distribution():
    g = torch.Generator().manual_seed(0)
    t = surface_samples(torch.zeros(200_000), 1, 0.03, clip=10.0, generator=g)
    assert abs(t.std().item() / 0.03 - 1) < 0.01 and abs(t.mean().item()) < 3e-4


@st.composite
def depth_case(draw):
    g = torch.Generator().manual_seed(draw(seeds))
    R = draw(st.integers(1, 40))
    depth = torch.rand(R, generator=g, dtype=torch.float64) * 4
    depth = torch.where(torch.rand(R, generator=g) < 0.3, torch.zeros_like(depth), depth)  # invalid
    near = torch.where(
        torch.rand(R, generator=g) < 0.5,
        torch.rand(R, generator=g, dtype=torch.float64),
        torch.zeros(R, dtype=torch.float64),
    )
    other = torch.rand(R, generator=g) < 0.3
    # where the free-space samples end (e.g. a box's exit): none, or a number per ray
    cut = draw(st.sampled_from([None, "rays"]))
    if cut == "rays":
        cut = torch.rand(R, generator=g, dtype=torch.float64) * 4
    return depth, near, other, cut, draw(st.integers(0, 5)), draw(st.integers(0, 10)), g


@given(case=depth_case())
def test_depth_guided_samples_per_ray(case):
    depth, near, other, cut, n_c, n_s, g = case
    if n_c + n_s == 0:
        with pytest.raises(ValueError):
            depth_guided_samples(depth, n_c, n_s, far=5.0)
        return
    clip, eps = 0.1, 0.05
    t = depth_guided_samples(
        depth,
        n_c,
        n_s,
        near=near,
        far=5.0,
        stratified_far=cut,
        other=other,
        generator=g,
        surface_clip=clip,
        other_eps=eps,
    )
    assert t.shape == (depth.shape[0], n_c + n_s) and torch.isfinite(t).all()
    assert (t.diff(dim=-1) >= 0).all()
    tol = 1e-12
    for r in range(depth.shape[0]):
        d, lo, ts = depth[r].item(), near[r].item(), t[r].tolist()
        assert all(x >= lo - tol for x in ts)
        if d <= 0:  # invalid: stratified over [near, far]
            width = (5.0 - lo) / (n_c + n_s)
            assert all(
                lo + i * width - tol <= x <= lo + (i + 1) * width + tol for i, x in enumerate(ts)
            )
            continue
        surf = max(d, lo)
        before = max(surf - clip, lo)
        # the samples taken before the surface lie in [near, before] and the rest near the surface
        end = surf + eps if other[r] else surf + clip
        assert all(x <= end + tol for x in ts)
        close = [x for x in ts if x >= before - tol]
        assert len(close) >= n_s
        # the n_c free-space samples: one per stratum of [near, end]
        stop = before if cut is None else min(max(cut[r].item(), lo), before)
        free = sorted(ts)[:n_c] if n_c and stop < before - tol else None
        if free is not None:  # (they lie before every surface sample: the first n_c)
            width = (stop - lo) / n_c
            assert all(
                lo + i * width - tol <= x <= lo + (i + 1) * width + tol for i, x in enumerate(free)
            ), "free-space samples end at stratified_far"
        if other[r]:
            assert all(x <= surf + eps + tol for x in ts), (
                "samples stop just behind another model's surface"
            )


def test_depth_guided_is_reproducible_and_vmap_defaults():
    depth = torch.tensor([[1.0, 2.0, 0.0], [3.0, 0.5, 1.5]])
    a = depth_guided_samples(depth, 1, 9, far=4.0, generator=torch.Generator().manual_seed(0))
    b = depth_guided_samples(depth, 1, 9, far=4.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.shape == (2, 3, 10)
    surface = a[0, 0, 1:]
    assert ((surface - 1.0).abs() <= 0.1 + 1e-6).all()


def test_bad_inputs():
    with pytest.raises(ValueError, match="positive int"):
        stratified_samples(torch.zeros(2), 1.0, 0)
    with pytest.raises(ValueError, match="far must not be smaller"):
        stratified_samples(torch.ones(2), 0.0, 3)
    with pytest.raises(ValueError, match="does not broadcast"):
        stratified_samples(torch.zeros(2), torch.ones(3), 3)
    with pytest.raises(ValueError, match="noise must have shape"):
        stratified_samples(torch.zeros(2), 1.0, 3, noise=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="std must be non-negative"):
        surface_samples(torch.zeros(2), 3, -1.0)
    with pytest.raises(ValueError, match="floating"):
        depth_guided_samples(torch.zeros(2, dtype=torch.long), 1, 9, far=1.0)
    with pytest.raises(ValueError, match="other must be a bool"):
        depth_guided_samples(torch.zeros(2), 1, 9, far=1.0, other=torch.zeros(3, dtype=torch.bool))
