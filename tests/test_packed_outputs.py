"""PackedOutputs: one flat buffer per dtype for a captured step's small outputs (CPU)."""

import pytest
import torch

from warp_afford.packed_outputs import PackedOutputs


def test_copies_equal_the_sources_at_write_and_ignore_later_changes():
    a = torch.arange(6, dtype=torch.float32).view(2, 3)
    b = torch.tensor([True, False, True])
    c = torch.tensor(7, dtype=torch.long)  # 0-d
    d = torch.ones(4, dtype=torch.float32)
    e = torch.zeros(0, 5, dtype=torch.float32)  # empty
    pack = PackedOutputs([a, b, c, d, e, a])  # a twice: one entry
    assert pack.num_buffers == 3 and len(pack.sources) == 5
    pack.write()
    cp = pack.copies()
    for t in (a, b, c, d, e):
        got = cp[id(t)]
        assert got.dtype == t.dtype and got.shape == t.shape and torch.equal(got, t)
        assert got.numel() == 0 or got.data_ptr() != t.data_ptr()
    a.add_(100.0)
    b.logical_not_()
    c.fill_(-1)
    assert torch.equal(cp[id(a)], torch.arange(6, dtype=torch.float32).view(2, 3))
    assert torch.equal(cp[id(b)], torch.tensor([True, False, True])) and int(cp[id(c)]) == 7
    pack.write()  # a new write and copy see the new values; the old copies stay
    cp2 = pack.copies()
    assert torch.equal(cp2[id(a)], a) and int(cp2[id(c)]) == -1 and int(cp[id(c)]) == 7


def test_non_contiguous_sources_and_no_sources():
    base = torch.arange(12, dtype=torch.float32).view(3, 4)
    col = base[:, 1]  # a strided view
    pack = PackedOutputs([col])
    pack.write()
    assert torch.equal(pack.copies()[id(col)], torch.tensor([1.0, 5.0, 9.0]))
    empty = PackedOutputs([])
    empty.write()
    assert empty.num_buffers == 0 and empty.copies() == {}


def test_bad_sources_are_named():
    with pytest.raises(TypeError, match="got float"):
        PackedOutputs([torch.zeros(2), 1.0])
