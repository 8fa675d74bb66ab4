"""Checkpoints: atomic, tensors-only, bit-for-bit continuation, clear errors."""

import os

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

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
    with pytest.raises(OSError, match=r"cannot write .*ckpt.pt: disk died"):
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


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return (
            isinstance(b, torch.Tensor)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and torch.equal(
                a.view(torch.uint8) if a.dim() else a, b.view(torch.uint8) if b.dim() else b
            )
        )
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_equal, a, b))
    return type(a) is type(b) and (a == b or (a != a and b != b))


def test_flipping_64_bytes_in_the_middle_is_named(tmp_path):
    """The issue's repro: 64 bytes flipped in the middle of a save_bank file."""
    bank = ModelBank(factory, seed=0)
    bank.add(3)
    train(bank, 3, 0)
    path = save_bank(bank, tmp_path / "bank.pt")
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"bank\.pt is (truncated or )?corrupt"):
        load_bank(path, factory)


@settings(max_examples=150, deadline=None)
@given(
    flips=st.lists(
        st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=4
    ),
    which=st.sampled_from(["bank", "mapper-like"]),
)
def test_corrupted_checkpoints_fail_loudly_or_load_unchanged(tmp_path_factory, flips, which):
    """Random bytes at random offsets of real checkpoints: every load either raises the clear
    ValueError naming the file or returns a state equal to the original (bit for bit)."""
    folder = tmp_path_factory.mktemp("fuzz")
    original_path = folder / "orig.pt"
    if which == "bank":
        bank = ModelBank(factory, seed=1)
        bank.add(3)
        train(bank, 2, 1)
        save_bank(bank, original_path, extra={"note": "x", "ids": [1, 2]})
    else:
        g = torch.Generator().manual_seed(0)
        save_state(
            {
                "frames": [
                    {
                        "rgb": torch.randint(0, 255, (4, 5, 3), generator=g, dtype=torch.uint8),
                        "depth": torch.rand(4, 5, generator=g),
                        "index": i,
                    }
                    for i in range(3)
                ],
                "steps": 12,
                "lr": 1e-3,
                "name": "run",
                "flag": True,
                "none": None,
            },
            original_path,
        )
    original = load_state(original_path)
    data = bytearray(original_path.read_bytes())
    for where, value in flips:
        data[int(where * len(data))] ^= value
    bad = folder / "bad.pt"
    bad.write_bytes(bytes(data))
    try:
        loaded = load_state(bad)
    except ValueError as err:
        assert "bad.pt" in str(err)
        return
    assert _equal(original, loaded), "a corrupted checkpoint loaded as a different state"


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_checkpoints_get_the_mode_of_an_ordinary_file(tmp_path):
    old = os.umask(0o022)
    try:
        path = save_state({"a": 1}, tmp_path / "state.pt")
        (tmp_path / "plain").write_bytes(b"")
        assert path.stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)
