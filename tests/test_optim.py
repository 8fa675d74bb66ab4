"""BatchedAdamW / BatchedAdam equal one torch.optim optimiser per slot, bit for bit."""

from unittest import mock

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from batchfield import optim
from batchfield.fused import fused_kernel
from batchfield.optim import BatchedAdam, BatchedAdamW, fused_adam

lrs = st.floats(1e-4, 1e-1)
wds = st.one_of(st.just(0.0), st.floats(1e-4, 0.5))


@st.composite
def optim_case(draw):
    K = draw(st.integers(1, 6))
    # a row of 129 x 130 elements is longer than the engine's block of 16384: it is cut in pieces
    shape = st.one_of(st.lists(st.integers(1, 4), min_size=0, max_size=2), st.just([129, 130]))
    shapes = draw(st.lists(shape, min_size=1, max_size=3))
    steps = draw(st.lists(st.lists(st.booleans(), min_size=K, max_size=K), min_size=1, max_size=12))
    return {
        "K": K,
        "shapes": [tuple(s) for s in shapes],
        "lr": draw(st.lists(lrs, min_size=K, max_size=K)),
        "wd": draw(st.lists(wds, min_size=K, max_size=K)),
        "steps": steps,  # which slots take part in each step
        "drop": draw(
            st.lists(st.integers(0, len(shapes) - 1), max_size=2)
        ),  # params without grad sometimes
        "seed": draw(st.integers(0, 2**31 - 1)),
        "betas": draw(st.sampled_from([(0.9, 0.999), (0.8, 0.95), (0.0, 0.5)])),
        "eps": draw(st.sampled_from([1e-8, 1e-15, 1e-3])),
        # share of gradient entries that are exactly zero (dead units, cells without points: zero
        # second moments, which the engine's square root treats apart)
        "zeros": draw(st.sampled_from([0.0, 0.5, 1.0])),
        # weights and gradients so small that the gradients' squares underflow to zero while the
        # first moment does not (and the update is still seen in the weights)
        "scale": draw(st.sampled_from([1.0, 1e-25, 1e-170])),
    }


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("decoupled", [True, False])
@given(case=optim_case())
def test_batched_adam_equals_torch_optimizers(case, dtype, decoupled, fused):
    """Bit for bit against one torch optimiser per slot, with the engine's one-pass update (where
    it is available and passed its check) and with the torch sequence."""
    if fused:
        if fused_kernel() is None:
            pytest.skip("the engine is not built: its one-pass update cannot be compared")
        taken = []  # (every grad there, the one-pass update used) per call
        real = BatchedAdamW._fused

        def spy(self, names, *args):
            kernel = real(self, names, *args)
            taken.append((all(self.params[k].grad is not None for k in names), kernel is not None))
            return kernel

        with mock.patch.object(BatchedAdamW, "_fused", spy):
            check_against_torch(case, dtype, decoupled)
        if fused_adam(dtype, case["betas"], case["eps"], decoupled) is not None:
            # every step it applied to took it (not the torch sequence a second time)
            assert all(used for ready, used in taken if ready), taken
    else:
        with (
            mock.patch.object(optim, "fused_adam", lambda *a: None),
            mock.patch.object(BatchedAdamW, "_fused_kernel_for", staticmethod(lambda g: None)),
        ):
            check_against_torch(case, dtype, decoupled)


def check_against_torch(case, dtype, decoupled):
    K, shapes = case["K"], case["shapes"]
    g = torch.Generator().manual_seed(case["seed"])
    stacked = {
        f"p{j}": (torch.randn(K, *s, generator=g, dtype=dtype) * case["scale"]).requires_grad_(True)
        for j, s in enumerate(shapes)
    }
    cls = BatchedAdamW if decoupled else BatchedAdam
    opt = cls(stacked, lr=1e-3, betas=case["betas"], eps=case["eps"], weight_decay=0.0)
    opt.set_hparams(range(K), lr=case["lr"], weight_decay=case["wd"])
    ref_cls = torch.optim.AdamW if decoupled else torch.optim.Adam
    refs = [
        [p[k].detach().clone().requires_grad_(True) for p in stacked.values()] for k in range(K)
    ]
    ref_opts = [
        ref_cls(
            refs[k],
            lr=case["lr"][k],
            weight_decay=case["wd"][k],
            betas=case["betas"],
            eps=case["eps"],
        )
        for k in range(K)
    ]
    for t, mask in enumerate(case["steps"]):
        ids = [k for k in range(K) if mask[k]]
        dropped = {case["drop"][t % len(case["drop"])]} if case["drop"] and t % 3 == 1 else set()
        for j, p in enumerate(stacked.values()):
            grad = torch.randn(p.shape, generator=g, dtype=dtype) * case["scale"]
            grad[torch.rand(p.shape, generator=g) < case["zeros"]] = 0
            p.grad = None if j in dropped else grad
        opt.step(ids)
        for k in ids:
            for j, (r, p) in enumerate(zip(refs[k], stacked.values())):
                r.grad = None if j in dropped else p.grad[k].clone()
            ref_opts[k].step()
    for k in range(K):
        for j, (r, name) in enumerate(zip(refs[k], stacked)):
            assert torch.equal(stacked[name][k].detach(), r.detach()), (k, name)
            state = ref_opts[k].state.get(r)
            if state:
                assert torch.equal(opt.exp_avg[name][k], state["exp_avg"])
                assert torch.equal(opt.exp_avg_sq[name][k], state["exp_avg_sq"])
                assert opt.steps[j, k].item() == int(state["step"].item())
            else:
                assert opt.steps[j, k].item() == 0
                assert not opt.exp_avg[name][k].any()


def test_slots_outside_step_are_untouched():
    w = torch.randn(5, 3, requires_grad=True)
    opt = BatchedAdamW({"w": w}, lr=0.1, weight_decay=0.5)
    w.grad = torch.ones_like(w)
    opt.step([0, 1])
    before = w.detach().clone(), opt.exp_avg["w"].clone(), opt.exp_avg_sq["w"].clone()
    w.grad = torch.ones_like(w)
    opt.step([1, 3])
    assert torch.equal(w[[0, 2, 4]], before[0][[0, 2, 4]])
    assert torch.equal(opt.exp_avg["w"][0], before[1][0])
    assert torch.equal(opt.exp_avg_sq["w"][0], before[2][0])
    assert opt.steps[0].tolist() == [1, 2, 0, 1, 0]


def test_reset_and_rebind_growth():
    w = torch.randn(2, 3, requires_grad=True)
    opt = BatchedAdamW({"w": w}, lr=0.1)
    w.grad = torch.ones_like(w)
    opt.step([0, 1])
    opt.reset([1])
    assert opt.steps[0].tolist() == [1, 0]
    assert not opt.exp_avg["w"][1].any() and opt.exp_avg["w"][0].any()
    big = torch.zeros(4, 3, requires_grad=True)
    with torch.no_grad():
        big[:2] = w
    opt.rebind({"w": big})
    assert opt.capacity == 4 and opt.steps.shape == (1, 4) and opt.lr.tolist() == [0.1] * 4
    assert torch.equal(opt.exp_avg["w"][0], torch.full((3,), 0.1))


def test_state_dict_round_trip_continues_identically():
    g = torch.Generator().manual_seed(0)
    grads = [torch.randn(3, 4, generator=g) for _ in range(10)]
    w1 = torch.randn(3, 4, generator=g, requires_grad=True)
    w2 = w1.detach().clone().requires_grad_(True)
    o1 = BatchedAdamW({"w": w1}, lr=0.05, weight_decay=0.1)
    o1.set_hparams([2], lr=0.2)
    for G in grads[:5]:
        w1.grad = G.clone()
        o1.step([0, 2])
    o2 = BatchedAdamW({"w": w2}, lr=1.0)
    with torch.no_grad():
        w2.copy_(w1)
    o2.load_state_dict(o1.state_dict())
    for G in grads[5:]:
        w1.grad, w2.grad = G.clone(), G.clone()
        o1.step([0, 1, 2])
        o2.step([0, 1, 2])
    assert torch.equal(w1, w2)


def test_bad_arguments():
    w = torch.zeros(3, 2, requires_grad=True)
    with pytest.raises(ValueError, match="betas"):
        BatchedAdamW({"w": w}, betas=(1.0, 0.9))
    with pytest.raises(ValueError, match="same leading slot dimension"):
        BatchedAdamW({"a": w, "b": torch.zeros(4, 2, requires_grad=True)})
    opt = BatchedAdamW({"w": w})
    with pytest.raises(ValueError, match="out of range"):
        opt.step([3])
    with pytest.raises(ValueError, match="unique"):
        opt.step([1, 1])
    with pytest.raises(ValueError, match="2 values for 3 slots"):
        opt.set_hparams([0, 1, 2], lr=[0.1, 0.2])
    with pytest.raises(ValueError, match="non-negative"):
        opt.set_hparams([0], lr=-1.0)
    with pytest.raises(ValueError, match="shape"):
        opt.load_state_dict(BatchedAdamW({"w": torch.zeros(4, 2, requires_grad=True)}).state_dict())


@pytest.mark.skipif(fused_kernel() is None, reason="the engine is not built")
def test_the_one_pass_update_is_taken_where_torch_vectorises_with_fma():
    """On CPU builds whose kernels use fused multiply-adds (AVX2, AVX-512) the engine's one-pass
    Adam(W) passes its bit-identity check, for AdamW and Adam, float32 and float64 — so the
    property test above really runs it."""
    if torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"):
        pytest.skip("torch's CPU kernels here are not the FMA ones the engine mirrors")
    for dtype in (torch.float32, torch.float64):
        for decoupled in (True, False):
            assert fused_adam(dtype, (0.9, 0.999), 1e-8, decoupled) is not None


@pytest.mark.skipif(fused_kernel() is None, reason="the engine is not built")
def test_a_failed_identity_check_falls_back_to_the_torch_sequence(monkeypatch):
    monkeypatch.setitem(optim._fused_checked, (torch.float32, (0.9, 0.999), 1e-8, True), False)
    w = torch.zeros(3, 4, requires_grad=True)
    opt = BatchedAdamW({"w": w}, lr=0.1)
    assert opt._fused(["w"], torch.float32, w.device) is None  # no grad yet: not applicable
    w.grad = torch.ones(3, 4)
    assert opt._fused(["w"], torch.float32, w.device) is None  # the check said no
    opt.step([0, 2])
    assert torch.equal(w.detach()[1], torch.zeros(4)) and (w.detach()[0] < 0).all()


def test_nonfinite_finds_exactly_the_faulty_slots():
    w = torch.zeros(5, 3, 7, requires_grad=True)
    b = torch.zeros(5, 2, requires_grad=True)
    opt = BatchedAdamW({"w": w, "b": b})
    w.grad = torch.full((5, 3, 7), 3e38)  # huge but finite: sums would overflow, still no fault
    b.grad = torch.zeros(5, 2)
    w.grad[1, 2, 6] = float("nan")
    b.grad[3, 0] = float("-inf")
    assert opt.nonfinite(range(5)) == [1, 3]
    assert opt.nonfinite([0, 2, 4]) == []
    with mock.patch.object(BatchedAdamW, "_fused_kernel_for", staticmethod(lambda g: None)):
        assert opt.nonfinite(range(5)) == [1, 3]
