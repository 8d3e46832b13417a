"""Three-nearest-neighbour kernel of the feature propagation against a NumPy twin (CPU Warp)."""

import numpy as np
import pytest
import torch

from warp_afford.affordance.predictor import three_nn_torch
from warp_afford.kernels import three_nn


def numpy_three_nn(query, ref, k):
    """Exact squared distances, ascending; equal distances: the smaller index first (stable sort)."""
    d2 = ((query[:, :, None, :].astype(np.float64) - ref[:, None, :, :]) ** 2).sum(-1)  # [B, N, S]
    idx = np.argsort(d2, axis=-1, kind="stable")[..., :k]
    return np.take_along_axis(d2, idx, -1), idx


@pytest.mark.parametrize("n, s, k", [(300, 64, 3), (64, 300, 3), (7, 2, 2), (5, 1, 1), (1, 3, 3), (40, 3, 3)])
def test_matches_numpy(n, s, k):
    g = np.random.default_rng(10 * n + s)
    query = g.random((2, n, 3)).astype(np.float32)
    ref = g.random((2, s, 3)).astype(np.float32)
    d2, idx = three_nn(torch.from_numpy(query), torch.from_numpy(ref), k)
    want_d2, want_idx = numpy_three_nn(query, ref, k)
    assert d2.shape == idx.shape == (2, n, k) and idx.dtype == torch.int32
    np.testing.assert_array_equal(idx.numpy(), want_idx)
    np.testing.assert_allclose(d2.numpy(), want_d2, rtol=1e-5, atol=1e-7)


def test_ties_keep_the_smaller_index_and_a_coincident_point_is_at_distance_zero():
    ref = torch.tensor([[[1.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [0.0, 0, 0]]])
    query = torch.tensor([[[0.0, 0, 0], [2.0, 0, 0]]])
    d2, idx = three_nn(query, ref, 3)
    assert idx[0, 0].tolist() == [1, 4, 0]  # the two coincident points (d2 = 0) in index order, then x=1
    assert d2[0, 0].tolist() == [0.0, 0.0, 1.0]
    assert idx[0, 1].tolist() == [0, 2, 1]  # the two points at x=1 in index order


def test_empty_inputs_and_bad_k():
    d2, idx = three_nn(torch.zeros(2, 0, 3), torch.rand(2, 4, 3))
    assert d2.shape == idx.shape == (2, 0, 3)
    d2, idx = three_nn(torch.zeros(0, 5, 3), torch.zeros(0, 4, 3))
    assert d2.shape == (0, 5, 3)
    with pytest.raises(ValueError, match="k=3 neighbours asked from clouds of 2 reference points"):
        three_nn(torch.rand(1, 5, 3), torch.rand(1, 2, 3), 3)
    with pytest.raises(ValueError, match="k must be 1, 2 or 3, got 4"):
        three_nn(torch.rand(1, 5, 3), torch.rand(1, 8, 3), 4)


def test_same_neighbours_as_the_torch_topk_path():
    g = torch.Generator().manual_seed(0)
    query, ref = torch.rand(3, 256, 3, generator=g), torch.rand(3, 64, 3, generator=g)
    d2, idx = three_nn(query, ref)
    td2, tidx = three_nn_torch(query, ref)
    assert torch.equal(idx.long(), tidx)
    torch.testing.assert_close(d2, td2, rtol=1e-4, atol=1e-6)
