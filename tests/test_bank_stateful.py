"""Stateful property test: any sequence of bank operations keeps every live slot equal to an
independent nn.Module with its own torch.optim.AdamW.

Evaluations accumulate gradients until ``zero_grad``; ``step`` (all, or any subset of live slots,
evaluated or not, frozen or not) must update exactly the models a torch optimiser would (those with
a gradient), except frozen ones and those whose gradient is not finite, which stay bit for bit."""

import tempfile
import warnings
from pathlib import Path

import torch
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from batchfield import ModelBank, StackedMLP, load_bank, save_bank

IN, OUT = 3, 2
LRS = st.sampled_from([1e-3, 1e-2, 5e-2])
WDS = st.sampled_from([0.0, 0.013, 0.2])


def factory():
    return StackedMLP(IN, 6, 3, OUT, skip_layers=(2,))


class BankMachine(RuleBasedStateMachine):
    path = "stacked"

    def __init__(self):
        super().__init__()
        self.tmp = Path(tempfile.mkdtemp())
        self.ref: dict[int, tuple[torch.nn.Module, torch.optim.AdamW]] = {}
        self.frozen: set[int] = set()
        self.has_grad: set[int] = set()  # models with a gradient since their last zero_grad
        self.faulty: set[int] = set()  # ... and a non-finite one
        self.rng = torch.Generator().manual_seed(0)

    @initialize(capacity=st.integers(1, 3), seed=st.integers(0, 1000))
    def make(self, capacity, seed):
        self.bank = ModelBank(
            factory,
            capacity=capacity,
            seed=seed,
            dtype=torch.float64,
            lr=1e-2,
            weight_decay=0.013,
            backend=self.path,
        )

    def live(self):
        return sorted(self.ref)

    @rule(n=st.integers(1, 3), lr=LRS, wd=WDS)
    def add(self, n, lr, wd):
        ids = self.bank.add(n, lr=lr, weight_decay=wd)
        assert len(ids) == n and not set(ids) & set(self.ref)
        for i in ids:
            module = self.bank.export(i)
            self.ref[i] = (module, torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=wd))

    @precondition(lambda self: self.ref)
    @rule(data=st.data())
    def remove(self, data):
        ids = data.draw(st.lists(st.sampled_from(self.live()), min_size=1, unique=True))
        self.bank.remove(ids)
        for i in ids:
            del self.ref[i]
            self.frozen.discard(i)
            self.has_grad.discard(i)
            self.faulty.discard(i)

    @precondition(lambda self: self.ref)
    @rule(data=st.data(), freeze=st.booleans())
    def freeze_or_unfreeze(self, data, freeze):
        ids = data.draw(st.lists(st.sampled_from(self.live()), min_size=1, unique=True))
        if freeze:
            self.bank.freeze(ids)
            self.frozen.update(ids)
        else:
            self.bank.unfreeze(ids)
            self.frozen.difference_update(ids)

    @precondition(lambda self: self.ref)
    @rule(data=st.data(), n_points=st.integers(1, 6), backward=st.booleans())
    def evaluate(self, data, n_points, backward):
        """Evaluate some slots (frozen ones included) and, usually, backpropagate a per-model loss;
        gradients accumulate until zero_grad. Some models get a NaN or inf target."""
        ids = data.draw(st.lists(st.sampled_from(self.live()), min_size=1, unique=True))
        x = torch.randn(len(ids), n_points, IN, generator=self.rng, dtype=torch.float64)
        target = torch.randn(len(ids), n_points, OUT, generator=self.rng, dtype=torch.float64)
        poison = data.draw(st.lists(st.sampled_from(range(len(ids))), unique=True, max_size=2))
        for j in poison:
            target[j, 0, 0] = data.draw(st.sampled_from([float("nan"), float("inf")]))
        out = self.bank(x, ids=ids)
        if not backward:  # a forward alone gives no gradient
            return
        ((out - target) ** 2).mean(dim=(1, 2)).sum().backward()
        for j, i in enumerate(ids):
            module, _ = self.ref[i]
            ((module(x[j]) - target[j]) ** 2).mean().backward()
            self.has_grad.add(i)
            if j in poison:
                self.faulty.add(i)

    @precondition(lambda self: self.ref)
    @rule(data=st.data(), extra=st.integers(1, 3))
    def evaluate_across_growth(self, data, extra):
        """A forward, the capacity grown (every parameter stack replaced), then the backward:
        the evaluated slots still get their gradients."""
        ids = data.draw(st.lists(st.sampled_from(self.live()), min_size=1, unique=True))
        x = torch.randn(len(ids), 3, IN, generator=self.rng, dtype=torch.float64)
        out = self.bank(x, ids=ids)
        self.bank.grow(self.bank.capacity + extra)
        out.square().mean(dim=(1, 2)).sum().backward()
        for j, i in enumerate(ids):
            module, _ = self.ref[i]
            module(x[j]).square().mean().backward()
            self.has_grad.add(i)

    @precondition(lambda self: self.ref)
    @rule(data=st.data(), backward=st.booleans())
    def evaluate_packed(self, data, backward):
        """A packed call: points routed to live slots (frozen ones included) in random order,
        any number per slot, some none; only the slots that got points have a gradient."""
        live = self.live()
        owners = data.draw(st.lists(st.sampled_from(live), min_size=0, max_size=12), label="owners")
        model_ids = torch.tensor(owners, dtype=torch.long)
        x = torch.randn(len(owners), IN, generator=self.rng, dtype=torch.float64)
        target = torch.randn(len(owners), OUT, generator=self.rng, dtype=torch.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the vmap backend pads, and says so
            out = self.bank(x, model_ids=model_ids)
        assert out.shape == (len(owners), OUT)
        if not backward or not owners:
            return
        ((out - target) ** 2).sum().backward()
        for i in set(owners):
            mask = model_ids == i
            module, _ = self.ref[i]
            ((module(x[mask]) - target[mask]) ** 2).sum().backward()
            self.has_grad.add(i)

    @precondition(lambda self: self.ref)
    @rule(data=st.data())
    def step(self, data):
        """step() or step(ids) with any live slots: evaluated or not, frozen or not."""
        ids = data.draw(
            st.none() | st.lists(st.sampled_from(self.live()), unique=True), label="ids"
        )
        named = self.live() if ids is None else ids
        before = {i: self._snapshot(i) for i in self.faulty}
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            stepped = self.bank.step(ids)
        expected = sorted(
            i for i in named if i in self.has_grad and i not in self.frozen | self.faulty
        )
        assert stepped == expected
        assert self.bank.last_skipped == sorted(
            i for i in named if i in self.faulty and i not in self.frozen
        )
        for i in expected:  # a torch optimiser steps exactly the models with gradients
            self.ref[i][1].step()
        for i, snap in before.items():  # a faulty slot is never changed, bit for bit
            now = self._snapshot(i)
            assert all(torch.equal(a, b) for a, b in zip(snap, now))

    def _snapshot(self, i):
        opt = self.bank.optimizer
        return (
            [self.bank.leaves[k][i].clone() for k in opt.names]
            + [opt.exp_avg[k][i].clone() for k in opt.names]
            + [opt.exp_avg_sq[k][i].clone() for k in opt.names]
            + [opt.steps[:, i].clone()]
        )

    @rule()
    def zero_grad(self):
        self.bank.zero_grad()
        for _, opt in self.ref.values():
            opt.zero_grad()
        self.has_grad.clear()
        self.faulty.clear()

    @precondition(lambda self: self.ref)
    @rule(data=st.data(), lr=LRS, wd=WDS)
    def change_hparams(self, data, lr, wd):
        ids = data.draw(st.lists(st.sampled_from(self.live()), min_size=1, unique=True))
        self.bank.set_hparams(ids, lr=lr, weight_decay=wd)
        for i in ids:
            for group in self.ref[i][1].param_groups:
                group["lr"], group["weight_decay"] = lr, wd

    @rule(extra=st.integers(0, 4))
    def grow(self, extra):
        self.bank.grow(self.bank.capacity + extra)

    @rule()
    def save_and_load(self):
        path = save_bank(self.bank, self.tmp / "bank.pt")
        skipped = dict(self.bank.skipped)
        self.bank = load_bank(path, factory, backend=self.path)
        assert self.bank.skipped == skipped
        self.zero_grad()  # a loaded bank starts without gradients, like a freshly built module

    @precondition(lambda self: self.ref)
    @rule(data=st.data())
    def export(self, data):
        i = data.draw(st.sampled_from(self.live()))
        x = torch.randn(4, IN, generator=self.rng, dtype=torch.float64)
        torch.testing.assert_close(self.bank.export(i)(x), self.ref[i][0](x), rtol=1e-9, atol=1e-12)

    @invariant()
    def live_slots_equal_reference(self):
        if not hasattr(self, "bank"):
            return
        assert self.bank.live_ids == self.live()
        assert all(self.bank.is_frozen(i) == (i in self.frozen) for i in self.live())
        hp = self.bank.hparams()
        for k, i in enumerate(self.live()):
            module, opt = self.ref[i]
            assert hp["lr"][k] == opt.param_groups[0]["lr"]
            assert hp["weight_decay"][k] == opt.param_groups[0]["weight_decay"]
            for name, p in module.named_parameters():
                torch.testing.assert_close(
                    self.bank.leaves[name][i], p.detach(), rtol=1e-9, atol=1e-12
                )
                state = opt.state.get(p)
                row = self.bank.optimizer.names.index(name)
                if state:
                    for moment in ("exp_avg", "exp_avg_sq"):
                        torch.testing.assert_close(
                            getattr(self.bank.optimizer, moment)[name][i],
                            state[moment],
                            rtol=1e-9,
                            atol=1e-12,
                        )
                    assert self.bank.optimizer.steps[row, i].item() == int(state["step"].item())
                else:
                    assert self.bank.optimizer.steps[row, i].item() == 0


class VmapBankMachine(BankMachine):
    path = "vmap"


TestStackedBankStateful = BankMachine.TestCase
TestVmapBankStateful = VmapBankMachine.TestCase
for _case in (TestStackedBankStateful, TestVmapBankStateful):
    _case.settings = settings(
        _case.settings, max_examples=25, stateful_step_count=30, deadline=None
    )
del _case  # (a module-level TestCase name would be collected a second time)


def reused_slot_matches_a_fresh_torch_optimizer() -> bool:
    """Train a slot, remove it, add a model into the freed slot and step it once: does it equal
    a fresh module with a fresh ``torch.optim.AdamW`` (float64, to rounding: the batched product
    and the plain one round differently)?"""
    g = torch.Generator().manual_seed(0)
    bank = ModelBank(factory, capacity=2, seed=0, dtype=torch.float64, lr=1e-2)
    bank.add(2)
    for _ in range(3):
        bank(torch.randn(2, 5, IN, generator=g, dtype=torch.float64)).square().sum().backward()
        bank.step()
        bank.zero_grad()
    bank.remove([0])
    (slot,) = bank.add(1)
    assert slot == 0  # (the freed slot is reused)
    module = bank.export(slot)
    opt = torch.optim.AdamW(module.parameters(), lr=1e-2)
    x = torch.randn(1, 5, IN, generator=g, dtype=torch.float64)
    bank(x, ids=[slot]).square().sum().backward()
    bank.step([slot])
    module(x[0]).square().sum().backward()
    opt.step()
    return all(
        torch.allclose(bank.leaves[name][slot].detach(), p.detach(), rtol=1e-9, atol=1e-12)
        for name, p in module.named_parameters()
    )


def test_a_reused_slot_starts_with_fresh_optimiser_state(monkeypatch):
    """A model added into a freed slot starts with zero moments and step count, as a fresh torch
    optimiser; the mutant that keeps its predecessor's moments is caught by the same check."""
    from batchfield.optim import BatchedAdamW

    assert reused_slot_matches_a_fresh_torch_optimizer()
    monkeypatch.setattr(BatchedAdamW, "reset", lambda self, ids: None)  # the mutant
    assert not reused_slot_matches_a_fresh_torch_optimizer()
