"""Stateful property test: any sequence of bank operations keeps every live slot equal to an
independent nn.Module with its own torch.optim.AdamW (only the models that took part in a step
are stepped in the reference)."""

import tempfile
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
    @rule(data=st.data(), n_points=st.integers(1, 6))
    def step(self, data, n_points):
        ids = data.draw(st.lists(st.sampled_from(self.live()), min_size=1, unique=True))
        x = torch.randn(len(ids), n_points, IN, generator=self.rng, dtype=torch.float64)
        target = torch.randn(len(ids), n_points, OUT, generator=self.rng, dtype=torch.float64)
        out = self.bank(x, ids=ids)
        ((out - target) ** 2).mean(dim=(1, 2)).sum().backward()
        stepped = self.bank.step()
        self.bank.zero_grad()
        assert stepped == sorted(i for i in ids if i not in self.frozen)
        for j, i in enumerate(ids):
            if i in self.frozen:
                continue
            module, opt = self.ref[i]
            opt.zero_grad()
            ((module(x[j]) - target[j]) ** 2).mean().backward()
            opt.step()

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
        self.bank = load_bank(path, factory, backend=self.path)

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
                    torch.testing.assert_close(
                        self.bank.optimizer.exp_avg[name][i],
                        state["exp_avg"],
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
for case in (TestStackedBankStateful, TestVmapBankStateful):
    case.settings = settings(case.settings, max_examples=25, stateful_step_count=30, deadline=None)
