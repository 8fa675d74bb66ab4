"""Checkpoints: atomic, tensors-only, bit-for-bit continuation, clear errors."""

import os

import pytest
import torch

from batchfield import ModelBank, StackedMLP, load_bank, load_state, save_bank, save_state
from batchfield.io import save_state as _save_state


def factory():
    return StackedMLP(3, 8, 3, 2, skip_layers=(1,))


def train(bank, steps, seed):
    g = torch.Generator().manual_seed(seed)
    for t in range(steps):
        ids = bank.live_ids if t % 2 == 0 else bank.live_ids[::2]
        x = torch.randn(len(ids), 6, 3, generator=g)
        bank(x, ids=ids).square().mean().backward()
        bank.step()
        bank.zero_grad()


@pytest.mark.parametrize("path", ["stacked", "vmap"])
def test_reload_continues_bit_for_bit(tmp_path, path):
    a = ModelBank(factory, capacity=2, seed=0, lr=1e-2, weight_decay=0.013, backend=path)
    a.add(3, lr=[1e-2, 3e-3, 2e-2])
    a.freeze([1])
    train(a, 5, seed=1)
    save_bank(a, tmp_path / "ckpt.pt", extra={"frame": 42, "names": ["chair", "mug"]})
    b = load_bank(tmp_path / "ckpt.pt", factory)
    assert b.backend == path and b.live_ids == a.live_ids and b.is_frozen(1)
    assert load_state(tmp_path / "ckpt.pt")["extra"] == {"frame": 42, "names": ["chair", "mug"]}
    train(a, 10, seed=2)
    train(b, 10, seed=2)
    assert (a.params == b.params).all()
    for k in a.optimizer.names:
        assert torch.equal(a.optimizer.exp_avg[k], b.optimizer.exp_avg[k])
        assert torch.equal(a.optimizer.exp_avg_sq[k], b.optimizer.exp_avg_sq[k])
    assert torch.equal(a.optimizer.steps, b.optimizer.steps)
    # the random stream is restored too: later adds are identical
    assert a.add(2) == b.add(2)
    assert (a.params == b.params).all()


def test_dtype_is_restored(tmp_path):
    a = ModelBank(factory, seed=0, dtype=torch.float64)
    a.add(1)
    save_bank(a, tmp_path / "d.pt")
    assert load_bank(tmp_path / "d.pt", factory).dtype == torch.float64


def test_truncated_file_gives_clear_error(tmp_path):
    bank = ModelBank(factory, seed=0)
    bank.add(2)
    path = save_bank(bank, tmp_path / "ckpt.pt")
    data = path.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated\.pt is truncated or corrupt"):
        load_bank(bad, factory)
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        load_bank(tmp_path / "missing.pt", factory)


def test_mismatched_architecture_gives_clear_error(tmp_path):
    bank = ModelBank(factory, seed=0)
    bank.add(1)
    save_bank(bank, tmp_path / "ckpt.pt")
    with pytest.raises(ValueError, match=r"ckpt.pt: the saved architecture differs"):
        load_bank(tmp_path / "ckpt.pt", lambda: StackedMLP(3, 16, 3, 2, skip_layers=(1,)))


def test_not_a_checkpoint_and_code_is_never_executed(tmp_path):
    torch.save({"hello": torch.ones(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a batchfield checkpoint"):
        load_state(tmp_path / "other.pt")

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    with open(tmp_path / "evil.pt", "wb") as fh:
        torch.save({"format": "batchfield-checkpoint", "format_version": 1, "state": Evil()}, fh)
    with pytest.raises(ValueError, match=r"evil\.pt"):
        load_state(tmp_path / "evil.pt")
    assert not (tmp_path / "pwned").exists()


def test_only_plain_values_are_saved(tmp_path):
    with pytest.raises(ValueError, match=r"state\['model'\] is a Linear"):
        save_state({"model": torch.nn.Linear(2, 2)}, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_write_is_atomic(tmp_path, monkeypatch):
    target = tmp_path / "ckpt.pt"
    save_state({"v": torch.tensor(1)}, target)

    def crash(*args, **kwargs):
        raise RuntimeError("disk died mid-write")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(RuntimeError, match="disk died"):
        _save_state({"v": torch.tensor(2)}, target)
    monkeypatch.undo()
    assert load_state(target)["v"].item() == 1  # the old checkpoint survives intact
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temp file left behind


def test_bad_bank_state_leaves_bank_unchanged():
    bank = ModelBank(factory, seed=0)
    bank.add(2)
    before = bank.params.clone()
    state = bank.state_dict()
    state["optimizer"]["exp_avg"]["head.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match=r"exp_avg\['head\.weight'\]"):
        bank.load_state_dict(state)
    assert (bank.params == before).all()
    with pytest.raises(ValueError, match="missing entries"):
        bank.load_state_dict({"version": 1})
