"""ModelBank: every live slot behaves like an independent nn.Module with its own torch AdamW."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from torch import nn

from batchfield import ModelBank, OccupancyColourMLP, StackedMLP
from reference import ReferenceMLP


def mlp_factory(in_f=3, hidden=8, layers=3, out_f=2, skips=(1,)):
    return lambda: StackedMLP(in_f, hidden, layers, out_f, skip_layers=skips)


class PlainNet(nn.Module):
    """Not a StackedModule: exercises the generic vmap path."""

    def __init__(self, in_f=3, hidden=8, out_f=2):
        super().__init__()
        self.body = nn.Sequential(
            nn.Linear(in_f, hidden), nn.Tanh(), nn.LayerNorm(hidden), nn.Linear(hidden, out_f)
        )

    def forward(self, x):
        return self.body(x)


PATHS = ["stacked", "vmap"]


@st.composite
def bank_case(draw):
    return {
        "in_f": draw(st.integers(1, 5)),
        "hidden": draw(st.integers(1, 10)),
        "layers": draw(st.integers(1, 4)),
        "out_f": draw(st.integers(1, 3)),
        "n_models": draw(st.integers(1, 7)),
        "removed": draw(st.lists(st.integers(0, 6), max_size=3, unique=True)),
        "subset_seed": draw(st.integers(0, 2**31 - 1)),
        "N": draw(st.integers(1, 12)),
        "seed": draw(st.integers(0, 2**31 - 1)),
    }


@pytest.mark.parametrize("path", PATHS)
@given(case=bank_case())
def test_forward_and_gradients_equal_independent_modules(case, path):
    skips = tuple(range(1, case["layers"]))[:1]
    factory = mlp_factory(case["in_f"], case["hidden"], case["layers"], case["out_f"], skips)
    bank = ModelBank(factory, capacity=2, seed=case["seed"], dtype=torch.float64, backend=path)
    ids = bank.add(case["n_models"])
    removed = [i for i in case["removed"] if i in ids and len(ids) > 1][: len(ids) - 1]
    if removed:
        bank.remove(removed)
    live = bank.live_ids
    g = torch.Generator().manual_seed(case["subset_seed"])
    perm = torch.randperm(len(live), generator=g).tolist()
    subset = [live[j] for j in perm[: 1 + int(torch.randint(len(live), (1,), generator=g))]]
    x = torch.randn(len(subset), case["N"], case["in_f"], generator=g, dtype=torch.float64)
    out = bank(x, ids=subset)
    upstream = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (out * upstream).sum().backward()
    for j, i in enumerate(subset):
        params = {n: p[i].detach() for n, p in bank.leaves.items()}
        ref = ReferenceMLP(params, case["layers"], skips, True)
        ref_out = ref(x[j])
        torch.testing.assert_close(out[j], ref_out, rtol=1e-10, atol=1e-10)
        (ref_out * upstream[j]).sum().backward()
        for n, p in ref.named_parameters():
            torch.testing.assert_close(bank.leaves[n].grad[i], p.grad, rtol=1e-10, atol=1e-10)
    untouched = [i for i in range(bank.capacity) if i not in subset]
    for p in bank.leaves.values():
        assert not p.grad[untouched].any()


@pytest.mark.parametrize("path", PATHS)
def test_generic_modules_and_stacked_modules_on_both_paths(path):
    factory = PlainNet if path == "vmap" else mlp_factory()
    bank = ModelBank(factory, capacity=4, seed=3, dtype=torch.float64, backend="auto")
    assert bank.backend == path
    ids = bank.add(3)
    x = torch.randn(3, 5, 3, dtype=torch.float64)
    out = bank(x, ids=ids)
    for j, i in enumerate(ids):
        torch.testing.assert_close(out[j], bank.export(i)(x[j]), rtol=1e-12, atol=1e-12)
    # a stacked module also runs on the vmap path, with the same result
    if path == "stacked":
        other = ModelBank(factory, capacity=4, seed=3, dtype=torch.float64, backend="vmap")
        other.add(3)
        torch.testing.assert_close(other(x), out, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("optimizer", ["adamw", "adam"])
def test_training_equals_torch_optimizer_per_model(path, optimizer):
    factory = mlp_factory() if path == "stacked" else PlainNet
    bank = ModelBank(
        factory,
        capacity=1,
        seed=7,
        dtype=torch.float64,
        lr=1e-2,
        weight_decay=0.05,
        optimizer=optimizer,
        backend=path,
    )
    ids = bank.add(4, lr=[1e-2, 2e-2, 5e-3, 1e-3], weight_decay=[0.05, 0.0, 0.1, 0.013])
    refs = {i: bank.export(i) for i in ids}
    cls = torch.optim.AdamW if optimizer == "adamw" else torch.optim.Adam
    hp = bank.hparams(ids)
    opts = {
        i: cls(refs[i].parameters(), lr=lr, weight_decay=wd)
        for i, lr, wd in zip(ids, hp["lr"], hp["weight_decay"])
    }
    bank.freeze([3])
    g = torch.Generator().manual_seed(0)
    for t in range(12):
        subset = [[0, 1, 2, 3], [1, 3], [2, 0], [3]][t % 4]
        x = torch.randn(len(subset), 9, 3, generator=g, dtype=torch.float64)
        bank(x, ids=subset).square().mean(dim=(1, 2)).sum().backward()
        stepped = bank.step()
        bank.zero_grad()
        assert stepped == sorted(i for i in subset if i != 3)
        for j, i in enumerate(subset):
            if i == 3:
                continue
            opts[i].zero_grad()
            refs[i](x[j]).square().mean().backward()
            opts[i].step()
    for i in ids:
        for n, p in refs[i].named_parameters():
            torch.testing.assert_close(bank.leaves[n][i], p.detach(), rtol=1e-9, atol=1e-12)
    frozen_start = bank.export(3)
    assert all(torch.equal(a, b) for a, b in zip(frozen_start.parameters(), refs[3].parameters()))
    assert bank.optimizer.steps[:, 3].eq(0).all()


def test_add_remove_reuse_and_growth_do_not_touch_others():
    bank = ModelBank(mlp_factory(), capacity=2, seed=0, weight_decay=0.1)
    ids = bank.add(2)
    x = torch.randn(2, 4, 3)
    bank(x).sum().backward()
    bank.step()
    bank.zero_grad()
    before = bank.state_dict()
    new = bank.add(3)  # grows 2 → 5 (need 5; doubling gives 4, so max(4, 5))
    assert new == [2, 3, 4] and bank.capacity == 5
    for k, p in before["params"].items():
        assert torch.equal(bank.leaves[k][:2], p)
        assert torch.equal(bank.optimizer.exp_avg[k][:2], before["optimizer"]["exp_avg"][k])
    bank.remove([0, 3])
    assert bank.live_ids == [1, 2, 4]
    again = bank.add(1)
    assert again == [0]
    assert bank.optimizer.steps[:, 0].eq(0).all(), "a reused slot starts with fresh optimiser state"
    assert not torch.equal(
        bank.leaves["layers.0.weight"][0], before["params"]["layers.0.weight"][0]
    )
    assert ids == [0, 1]


def test_capacity_grows_geometrically():
    bank = ModelBank(mlp_factory(hidden=4, layers=1, skips=()), capacity=1, seed=0)
    capacities = set()
    for _ in range(100):
        bank.add()
        capacities.add(bank.capacity)
    assert sorted(capacities) == [1, 2, 4, 8, 16, 32, 64, 128]


def test_same_seed_same_models_and_init_equals_factory():
    a = ModelBank(mlp_factory(), seed=5)
    b = ModelBank(mlp_factory(), seed=5)
    a.add(3)
    b.add(2)
    b.add(1)
    assert (a.params == b.params).all()
    # slot k starts exactly as the (k+2)-th factory() call under the same seed would
    # (the first call builds the template)
    torch.manual_seed(5)
    models = [mlp_factory()() for _ in range(4)]
    c = ModelBank(mlp_factory(), seed=None)
    c.add(3, init=models[1:])
    assert (a.params[:3] == c.params[:3]).all()


def test_params_tensordict_interop():
    bank = ModelBank(mlp_factory(), capacity=4, seed=1)
    ids = bank.add(3)
    td = bank.params
    assert td.batch_size == torch.Size([4])
    exported = [bank.export(i) for i in ids]
    stacked = TensorDict.from_modules(*exported)
    assert (stacked == td[ids]).all()
    # to_module: a plain module evaluates with slot 2's weights
    plain = mlp_factory()()
    td[2].to_module(plain)
    x = torch.randn(1, 5, 3)
    torch.testing.assert_close(plain(x[0]), bank(x, ids=[2])[0], rtol=1e-6, atol=1e-6)
    # add from a TensorDict of modules
    new = bank.add(2, init=stacked[:2])
    assert (bank.params[new] == td[:2]).all()
    # writing through bank.params changes the weights
    with torch.no_grad():
        bank.params["head", "bias"][0] = 7.0
    assert torch.equal(bank.leaves["head.bias"][0], torch.full((2,), 7.0))


def test_export_load_round_trip():
    bank = ModelBank(lambda: OccupancyColourMLP(6, 4, hidden_features=8), capacity=3, seed=0)
    ids = bank.add(2)
    m = bank.export(ids[1])
    assert isinstance(m, OccupancyColourMLP)
    x, c = torch.randn(2, 10, 6), torch.randn(2, 10, 4)
    logit, rgb = bank(x, c)
    ml, mr = m(x[1], c[1])
    torch.testing.assert_close(ml, logit[1], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(mr, rgb[1], rtol=1e-5, atol=1e-6)
    # train the exported module, load it back into the other slot
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.5)
    logit, rgb = bank(x, c)
    logit.sum().backward()  # the colour head gets no gradient: skipped, as torch.optim would
    bank.step()
    bank.zero_grad()
    assert bank.optimizer.steps[bank.optimizer.names.index("colour_out.weight")].eq(0).all()
    sum(t.sum() for t in bank(x, c)).backward()
    bank.step()
    bank.zero_grad()
    bank.load(ids[0], m)
    assert bank.optimizer.steps[:, ids[0]].eq(0).all()
    assert bank.optimizer.steps[:, ids[1]].tolist() == [2] * 10 + [1] * 4
    l2, _ = bank(x[:1], c[:1], ids=[ids[0]])
    torch.testing.assert_close(l2[0], m(x[0], c[0])[0], rtol=1e-5, atol=1e-6)
    bank.load(ids[1], TensorDict.from_module(m))
    assert (bank.params[ids[0]] == bank.params[ids[1]]).all()


def test_frozen_slots_are_evaluated_not_updated_and_resume():
    bank = ModelBank(mlp_factory(), capacity=3, seed=0, lr=0.1)
    bank.add(3)
    bank.freeze([1])
    x = torch.randn(3, 4, 3)
    before = bank.params[1].clone()
    out = bank(x)
    assert out.shape == (3, 4, 2)
    out.sum().backward()
    assert bank.step() == [0, 2]
    bank.zero_grad()
    assert (bank.params[1] == before).all()
    bank.unfreeze([1])
    bank(x).sum().backward()
    assert bank.step() == [0, 1, 2]
    assert not (bank.params[1] == before).all()


def test_per_slot_hparams_readable_and_settable():
    bank = ModelBank(mlp_factory(), seed=0, lr=1e-3, weight_decay=0.013)
    ids = bank.add(3, lr=[1e-3, 2e-3, 3e-3])
    assert bank.hparams()["lr"] == [1e-3, 2e-3, 3e-3]
    assert bank.hparams()["weight_decay"] == [0.013] * 3
    bank.set_hparams(ids[1:], lr=0.5, weight_decay=[0.0, 0.2])
    assert bank.hparams(ids) == {"lr": [1e-3, 0.5, 0.5], "weight_decay": [0.013, 0.0, 0.2]}


def test_device_and_dtype_moves_keep_optimizer_state(device):
    bank = ModelBank(mlp_factory(), capacity=2, seed=0)
    bank.add(2)
    bank(torch.randn(2, 4, 3)).sum().backward()
    bank.step()
    state = bank.optimizer.state_dict()
    bank.to(device=device, dtype=torch.float64)
    assert bank.leaves["head.weight"].device.type == device.type
    assert bank.leaves["head.weight"].dtype == torch.float64
    for k, v in state["exp_avg"].items():
        torch.testing.assert_close(bank.optimizer.exp_avg[k].cpu(), v.double())
    assert torch.equal(bank.optimizer.steps, state["steps"])
    out = bank(torch.randn(2, 4, 3, device=device, dtype=torch.float64))
    out.sum().backward()
    bank.step()
    assert bank.optimizer.steps.eq(2).all()


def test_bytes_per_model():
    bank = ModelBank(lambda: OccupancyColourMLP(87, 42, hidden_features=32), seed=0)
    sizes = bank.bytes_per_model()
    assert bank.parameters_per_model() == 11_300
    assert sizes["params"] == 45_200
    assert sizes["optimizer"] >= 2 * 45_200


def test_clear_errors_at_the_public_boundary():
    with pytest.raises(ValueError, match="factory"):
        ModelBank(StackedMLP(3, 4, 1, 1))
    with pytest.raises(ValueError, match="StackedModule"):
        ModelBank(PlainNet, backend="stacked")
    with pytest.raises(ValueError, match="no parameters"):
        ModelBank(nn.ReLU)
    with pytest.raises(ValueError, match="positive int"):
        ModelBank(mlp_factory(), capacity=0)
    bank = ModelBank(mlp_factory(), capacity=4, seed=0)
    with pytest.raises(ValueError, match="no live models"):
        bank(torch.randn(0, 2, 3))
    bank.add(2)
    with pytest.raises(ValueError, match=r"first \(slot\) dimension must be 2"):
        bank(torch.randn(3, 5, 3))
    with pytest.raises(ValueError, match="slot 3 is not live"):
        bank(torch.randn(1, 5, 3), ids=[3])
    with pytest.raises(ValueError, match="out of range"):
        bank(torch.randn(1, 5, 3), ids=[9])
    with pytest.raises(ValueError, match="more than once"):
        bank(torch.randn(2, 5, 3), ids=[1, 1])
    with pytest.raises(ValueError, match=r"dtype torch\.float64"):
        bank(torch.randn(2, 5, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="sum to 4, expected 3"):
        bank(torch.randn(2, 5, 4))
    with pytest.raises(ValueError, match="cannot shrink"):
        bank.grow(2)
    with pytest.raises(ValueError, match="not live"):
        bank.remove([3])
    with pytest.raises(ValueError, match="not live"):
        bank.export(2)
    with pytest.raises(ValueError, match="expected \\(8, 3\\)"):
        bank.load(0, StackedMLP(4, 8, 3, 2, skip_layers=(1,)))
    with pytest.raises(ValueError, match="init holds 1 models but n=2"):
        bank.add(2, init=[mlp_factory()()])
    with pytest.raises(ValueError, match="must contain ints"):
        bank.freeze([0.5])
    with pytest.raises(ValueError, match="integer tensor"):
        bank.freeze(torch.tensor([0.0]))
    with pytest.raises(ValueError, match="2 values for 1 slots"):
        bank.add(1, lr=[0.1, 0.2])


# ---------------------------------------------------------------------------- step semantics
def _state_of(bank, i):
    opt = bank.optimizer
    return (
        [bank.leaves[k][i].clone() for k in opt.names]
        + [opt.exp_avg[k][i].clone() for k in opt.names]
        + [opt.exp_avg_sq[k][i].clone() for k in opt.names]
        + [opt.steps[:, i].clone()]
    )


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("path", PATHS)
def test_step_updates_only_slots_with_gradients(path):
    factory = mlp_factory() if path == "stacked" else (lambda: PlainNet())
    bank = ModelBank(factory, capacity=4, seed=0, weight_decay=0.1, backend=path)
    bank.add(3)
    x = torch.randn(2, 5, 3)
    untouched = _state_of(bank, 2)
    assert bank.step() == [] and bank.step([0, 1, 2]) == []  # nothing evaluated yet
    bank(x, ids=[0, 1]).square().mean().backward()
    # slot 2 is named but was not evaluated: no zero-gradient AdamW step (no weight decay, no count)
    assert bank.step(ids=[1, 2]) == [1]
    assert _same(untouched, _state_of(bank, 2))
    bank.zero_grad()
    bank(x, ids=[0, 1])  # a forward alone gives no gradient
    assert bank.step() == []
    out = bank(x[:1], ids=[2])
    bank(x, ids=[0, 1]).square().mean().backward()  # this backward does not go through slot 2
    assert bank.step() == [0, 1]
    del out
    assert _same(untouched, _state_of(bank, 2))


@pytest.mark.parametrize("path", PATHS)
@given(
    k=st.integers(2, 5),
    faults=st.lists(
        st.tuples(st.integers(0, 5), st.integers(0, 4), st.sampled_from(["nan", "inf", "-inf"])),
        max_size=4,
    ),
)
def test_a_nonfinite_gradient_changes_neither_its_slot_nor_any_other(path, k, faults):
    """Two banks see the same data; one gets NaN/inf losses in random slots at random steps. The
    faulty slot keeps its weights and optimiser state bit for bit at each faulty step, and every
    other slot ends bit-identical to the clean bank's."""
    factory = mlp_factory() if path == "stacked" else (lambda: PlainNet())
    banks = [
        ModelBank(factory, capacity=k, seed=3, weight_decay=0.01, backend=path, dtype=torch.float64)
        for _ in range(2)
    ]
    for b in banks:
        b.add(k)
    gen = torch.Generator().manual_seed(0)
    ever_faulty = set()
    for t in range(6):
        x = torch.randn(k, 4, 3, generator=gen, dtype=torch.float64)
        y = torch.randn(k, 4, 2, generator=gen, dtype=torch.float64)
        bad = {slot % k: float(v) for step, slot, v in faults if step == t}
        y_bad = y.clone()
        for slot, v in bad.items():
            y_bad[slot, 0, 0] = v
        before = {i: _state_of(banks[1], i) for i in bad}
        for b, target in zip(banks, (y, y_bad)):
            ((b(x) - target) ** 2).mean(dim=(1, 2)).sum().backward()
        assert banks[0].step() == list(range(k))
        with (
            pytest.warns(RuntimeWarning, match="non-finite")
            if set(bad) - ever_faulty
            else _no_warning()
        ):
            stepped = banks[1].step()
        assert stepped == [i for i in range(k) if i not in bad]
        assert banks[1].last_skipped == sorted(bad)
        for i in bad:
            assert _same(before[i], _state_of(banks[1], i))
        ever_faulty |= set(bad)
        for b in banks:
            b.zero_grad()
    for i in range(k):
        if i not in ever_faulty:
            assert _same(_state_of(banks[0], i), _state_of(banks[1], i))
    counts = {}
    for step, slot, _ in faults:
        counts.setdefault(slot % k, set()).add(step)
    assert banks[1].skipped == {i: len(s) for i, s in counts.items()}


class _no_warning:
    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error", RuntimeWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def test_nonfinite_raise_mode_changes_nothing_and_names_the_slots():
    bank = ModelBank(mlp_factory(), capacity=3, seed=0, on_nonfinite="raise")
    bank.add(3)
    before = [_state_of(bank, i) for i in range(3)]
    x = torch.randn(3, 4, 3)
    x[1, 0, 0] = float("nan")
    bank(x).square().mean().backward()
    with pytest.raises(FloatingPointError, match=r"slots \[1\]"):
        bank.step()
    assert all(_same(b, _state_of(bank, i)) for i, b in enumerate(before))
    with pytest.raises(ValueError, match="on_nonfinite"):
        ModelBank(mlp_factory(), on_nonfinite="ignore")


def test_skip_counts_are_forgotten_with_the_model():
    bank = ModelBank(mlp_factory(), capacity=2, seed=0)
    bank.add(2)
    x = torch.randn(2, 4, 3)
    x[0] = float("inf")
    with pytest.warns(RuntimeWarning, match="slot 0"):
        bank(x).square().mean().backward()
        assert bank.step() == [1]
    assert bank.skipped == {0: 1}
    bank.remove([0])
    assert bank.skipped == {}


def test_huge_finite_gradients_are_not_faults():
    """A per-slot sum can overflow float32 for finite gradients: such a slot is still stepped."""
    bank = ModelBank(mlp_factory(), capacity=2, seed=0)
    bank.add(2)
    bank(torch.randn(2, 4, 3)).square().mean().backward()
    for p in bank.leaves.values():
        p.grad[0] = 3e38
    bank.leaves[bank.optimizer.names[0]].grad[1, 0] = float("nan")
    with pytest.warns(RuntimeWarning, match="slot 1"):
        assert bank.step() == [0]
    assert bank.last_skipped == [1]


def test_seed_contract_and_growth_rule_as_documented():
    """Slot 0 of ModelBank(seed=s) is the second factory() call after torch.manual_seed(s) (the
    first builds the template); add(n) grows the capacity to max(2 × capacity, live + n)."""
    factory = mlp_factory()
    bank = ModelBank(factory, capacity=8, seed=5)
    ids = bank.add(2)
    torch.manual_seed(5)
    factory()  # the template
    first, second = factory(), factory()
    for name, p in first.named_parameters():
        assert torch.equal(bank.leaves[name][ids[0]], p.detach())
        assert torch.equal(
            bank.leaves[name][ids[1]], dict(second.named_parameters())[name].detach()
        )
    assert ModelBank(factory, capacity=8, seed=0).add(48) and True
    big = ModelBank(factory, capacity=8, seed=0)
    big.add(48)
    assert big.capacity == 48
    big.add(1)
    assert big.capacity == 96


def test_weight_decay_default_matches_torch():
    assert ModelBank(mlp_factory(), seed=0).optimizer.default_weight_decay == 0.01
    assert torch.optim.AdamW([torch.zeros(1)]).defaults["weight_decay"] == 0.01
    adam = ModelBank(mlp_factory(), seed=0, optimizer="adam")
    assert (
        adam.optimizer.default_weight_decay
        == torch.optim.Adam([torch.zeros(1)]).defaults["weight_decay"]
    )


def test_optimizer_state_reads_a_slots_moments_like_torch():
    bank = ModelBank(mlp_factory(), capacity=2, seed=0, dtype=torch.float64)
    i, j = bank.add(2)
    plain = bank.export(i)
    opt = torch.optim.AdamW(plain.parameters(), lr=bank.optimizer.default_lr, weight_decay=0.01)
    x = torch.randn(1, 5, 3, dtype=torch.float64)
    for _ in range(2):
        bank(x, ids=[i]).square().mean().backward()
        bank.step()
        bank.zero_grad()
        opt.zero_grad()
        plain(x[0]).square().mean().backward()
        opt.step()
    state = bank.optimizer_state(i)
    for name, p in plain.named_parameters():
        assert state[name]["step"] == int(opt.state[p]["step"]) == 2
        torch.testing.assert_close(state[name]["exp_avg"], opt.state[p]["exp_avg"])
        torch.testing.assert_close(state[name]["exp_avg_sq"], opt.state[p]["exp_avg_sq"])
    assert all(s["step"] == 0 for s in bank.optimizer_state(j).values())
    state[name]["exp_avg"].fill_(7)  # a copy
    assert not torch.equal(bank.optimizer_state(i)[name]["exp_avg"], state[name]["exp_avg"])
    with pytest.raises(ValueError):
        bank.optimizer_state(5)


@pytest.mark.parametrize("backend", ["stacked", "vmap"])
def test_growth_between_forward_and_backward_keeps_the_gradients(backend):
    """A forward, then an add() that grows the capacity, then the backward: the evaluated slots
    get their gradients and are stepped exactly as one torch optimiser per model would."""
    bank = ModelBank(lambda: StackedMLP(3, 8, 2, 1), capacity=2, seed=0, backend=backend)
    bank.add(2)
    modules = [bank.export(k) for k in range(2)]
    opts = [torch.optim.AdamW(m.parameters(), lr=1e-3) for m in modules]
    x = torch.rand(2, 5, 3)
    loss = bank(x).square().sum()
    bank.add(3)  # capacity 2 -> 5: every parameter stack is replaced
    assert bank.capacity >= 5
    loss.backward()
    assert bank.step() == [0, 1]
    for k, (m, opt) in enumerate(zip(modules, opts)):
        m(x[k]).square().sum().backward()
        opt.step()
        for name, p in m.named_parameters():
            torch.testing.assert_close(bank.leaves[name][k], p.detach())
    assert all(not bank.leaves[n].grad[2:].any() for n in bank.leaves)
