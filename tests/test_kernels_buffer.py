"""ContactBuffer: appends, uniform evictions (chi-square), determinism, state_dict, CPU Warp."""

import numpy as np
import pytest
import torch

from warp_afford.kernels import ContactBuffer

# chi-square critical values at p = 0.001 (fixed seeds: these tests are deterministic on the CPU)
CHI2_999 = {7: 24.32, 39: 72.05}


def _marker_records(ids, values):
    ids = torch.as_tensor(ids, dtype=torch.int32)
    pos = torch.zeros((len(ids), 3), dtype=torch.float32)
    pos[:, 0] = torch.as_tensor(values, dtype=torch.float32)
    return ids, pos


def test_append_until_full_then_evict():
    cb = ContactBuffer(3, 4, seed=1)
    ids, pos = _marker_records([0, 1, 0, 1, 1, 0, 1, 1], [1, 2, 3, 4, 5, 6, 7, 8])
    cb.insert(ids, pos)
    np.testing.assert_array_equal(cb.counts.numpy(), [3, 4, 0])
    np.testing.assert_array_equal(cb.num_seen.numpy(), [3, 5, 0])
    assert cb.counts.dtype == torch.int32 and cb.num_seen.dtype == torch.int64
    np.testing.assert_array_equal(cb.records[0, :3, 0].numpy(), [1, 3, 6])  # CPU: insertion order
    obj1 = cb.records[1, :, 0].numpy()
    # object 1 got 2, 4, 5, 7 appended, then 8 replaced one of them
    assert 8 in obj1 and len(set(obj1.tolist()) & {2, 4, 5, 7}) == 3
    assert np.all(cb.records[2].numpy() == 0)


def test_valid_mask_flattened_inputs_and_bad_ids():
    cb = ContactBuffer(2, 8, seed=0)
    pos = torch.arange(2 * 3 * 3, dtype=torch.float32).reshape(2, 3, 3)  # [E, C, 3]
    ids = torch.tensor([[0, 0, -1], [1, 5, 1]], dtype=torch.int32)
    valid = torch.tensor([[True, False, True], [True, True, False]])
    cb.insert(ids, pos, valid)
    np.testing.assert_array_equal(cb.counts.numpy(), [1, 1])
    np.testing.assert_array_equal(cb.records[0, 0].numpy(), pos[0, 0].numpy())
    np.testing.assert_array_equal(cb.records[1, 0].numpy(), pos[1, 0].numpy())
    cb.insert(torch.zeros(0, dtype=torch.int32), torch.zeros(0, 3))  # empty insert is a no-op
    np.testing.assert_array_equal(cb.num_seen.numpy(), [1, 1])


def test_evictions_are_uniform():
    K, L, rounds = 2000, 8, 2
    cb = ContactBuffer(K, L, seed=123)
    ids = np.repeat(np.arange(K), L)
    cb.insert(*_marker_records(ids, np.tile(np.arange(L), K)))  # slot j holds marker j
    hist = np.zeros(L, np.int64)
    for r in range(rounds):
        before = cb.records[:, :, 0].clone().numpy()
        cb.insert(*_marker_records(np.arange(K), np.full(K, 100.0 + r)))
        after = cb.records[:, :, 0].numpy()
        changed = after != before
        assert np.all(changed.sum(1) == 1)  # exactly one slot replaced per object
        assert np.all(after[changed] == 100.0 + r)
        hist += np.bincount(np.argmax(changed, 1), minlength=L)
    expected = K * rounds / L
    chi2 = ((hist - expected) ** 2 / expected).sum()
    assert chi2 < CHI2_999[L - 1], (hist, chi2)
    np.testing.assert_array_equal(cb.counts.numpy(), np.full(K, L))
    np.testing.assert_array_equal(cb.num_seen.numpy(), np.full(K, L + rounds))


def test_reservoir_policy_keeps_uniform_sample():
    K, L, T = 2000, 8, 40
    cb = ContactBuffer(K, L, seed=7, policy="reservoir")
    for t in range(T):  # one launch per ordinal
        cb.insert(*_marker_records(np.arange(K), np.full(K, float(t))))
    kept = np.bincount(cb.records[:, :, 0].numpy().astype(np.int64).ravel(), minlength=T)
    expected = K * L / T
    chi2 = ((kept - expected) ** 2 / expected).sum()
    assert chi2 < CHI2_999[T - 1], (kept, chi2)


def _stream(cb, rng, steps=5):
    for _ in range(steps):
        m = 64
        ids = rng.integers(0, cb.num_objects, m)
        pos = rng.normal(size=(m, 3)).astype(np.float32)
        valid = rng.random(m) < 0.8
        cb.insert(torch.from_numpy(ids.astype(np.int32)), torch.from_numpy(pos), torch.from_numpy(valid))


def test_determinism_and_state_dict_round_trip():
    a, b, c = ContactBuffer(4, 16, seed=5), ContactBuffer(4, 16, seed=5), ContactBuffer(4, 16, seed=6)
    for cb in (a, b, c):
        _stream(cb, np.random.default_rng(0))
    assert torch.equal(a.records, b.records) and torch.equal(a.counts, b.counts)
    assert not torch.equal(a.records, c.records)  # evictions depend on the seed

    state = a.state_dict()
    assert isinstance(state["rng_counter"], torch.Tensor) and int(state["rng_counter"]) == a.rng_counter
    d = ContactBuffer(4, 16, seed=0)
    d.load_state_dict(state)
    _stream(a, np.random.default_rng(1))
    _stream(d, np.random.default_rng(1))
    assert torch.equal(a.records, d.records)
    assert torch.equal(a.num_seen, d.num_seen) and a.rng_counter == d.rng_counter
    # state_dict returns copies
    assert not torch.equal(state["num_seen"], a.num_seen)


def test_reset():
    cb = ContactBuffer(3, 4, seed=0)
    _stream(cb, np.random.default_rng(0), steps=1)
    cb.reset(torch.tensor([1]))
    assert cb.counts[1] == 0 and cb.num_seen[1] == 0 and torch.all(cb.records[1] == 0)
    assert cb.counts[0] > 0
    cb.reset()
    assert int(cb.counts.sum()) == 0 and int(cb.num_seen.sum()) == 0


def test_bad_arguments():
    with pytest.raises(ValueError):
        ContactBuffer(2, 4, policy="fifo")
    cb = ContactBuffer(2, 4)
    with pytest.raises(ValueError):
        cb.insert(torch.zeros(3, dtype=torch.int32), torch.zeros(2, 3))
