"""Farthest point sampling against a NumPy greedy FPS, CPU Warp."""

import numpy as np
import pytest
import torch

from warp_afford.kernels import farthest_point_sample, gather_points


def fps_numpy(points, num_samples, start=0, n_valid=None):
    """Greedy FPS (float32, argmax ties -> lowest index); cyclic repeats past the valid count."""
    n = points.shape[0] if n_valid is None else int(n_valid)
    if n == 0:
        return np.zeros(num_samples, np.int64), np.zeros(num_samples, bool)
    P = points[:n]
    dist = np.full(n, np.inf, np.float32)
    cur = start if 0 <= start < n else 0
    out = [cur]
    for _ in range(1, min(num_samples, n)):
        d = P - P[cur]
        d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]).astype(np.float32)
        dist = np.minimum(dist, d2)
        cur = int(np.argmax(dist))
        out.append(cur)
    m = len(out)
    return np.array([out[j % m] for j in range(num_samples)]), np.arange(num_samples) < m


@pytest.fixture(scope="module")
def clouds():
    rng = np.random.default_rng(0)
    return rng.normal(size=(4, 150, 3)).astype(np.float32)


def test_order_matches_numpy(clouds):
    idx = farthest_point_sample(torch.from_numpy(clouds), 40, start=5)
    assert idx.dtype == torch.int32 and idx.shape == (4, 40)
    for b in range(4):
        np.testing.assert_array_equal(idx[b].numpy(), fps_numpy(clouds[b], 40, start=5)[0])


def test_ragged_one_point_and_oversampling(clouds):
    valid = np.array([150, 10, 1, 0], np.int32)
    idx, uniq = farthest_point_sample(torch.from_numpy(clouds), 16, valid_counts=torch.from_numpy(valid),
                                      return_mask=True)
    for b in range(4):
        ref_i, ref_u = fps_numpy(clouds[b], 16, n_valid=valid[b])
        np.testing.assert_array_equal(idx[b].numpy(), ref_i)
        np.testing.assert_array_equal(uniq[b].numpy(), ref_u)
    assert np.all(idx[1].numpy() < 10) and len(set(idx[1, :10].tolist())) == 10
    assert np.all(idx[2].numpy() == 0) and uniq[2].sum() == 1
    assert uniq[3].sum() == 0


def test_ties_lowest_index_and_start_out_of_range():
    # integer grid: exact squared distances, many ties
    g = np.stack(np.meshgrid(np.arange(4), np.arange(3), np.arange(2), indexing="ij"), -1)
    g = g.reshape(1, -1, 3).astype(np.float32)
    idx = farthest_point_sample(torch.from_numpy(g), 24, start=0)
    np.testing.assert_array_equal(idx[0].numpy(), fps_numpy(g[0], 24)[0])
    assert sorted(idx[0].tolist()) == list(range(24))
    idx2 = farthest_point_sample(torch.from_numpy(g), 5, start=100)  # start outside -> 0
    np.testing.assert_array_equal(idx2[0].numpy(), fps_numpy(g[0], 5, start=100)[0])


def test_gather_points(clouds):
    idx = farthest_point_sample(torch.from_numpy(clouds), 8)
    got = gather_points(torch.from_numpy(clouds), idx)
    ref = np.take_along_axis(clouds, idx.numpy().astype(np.int64)[..., None], axis=1)
    np.testing.assert_array_equal(got.numpy(), ref)


def test_fps_start_beyond_valid_count_starts_at_zero():
    from warp_afford.kernels import farthest_point_sample
    pts = torch.rand(2, 10, 3)
    idx, m = farthest_point_sample(pts, 5, start=6, valid_counts=torch.tensor([3, 10], dtype=torch.int32),
                                   return_mask=True)
    assert idx[0, 0] == 0 and (idx[0] < 3).all() and idx[1, 0] == 6
    # N == 0 and B == 0 paths
    i0, m0 = farthest_point_sample(torch.zeros(2, 0, 3), 4, return_mask=True)
    assert (i0 == 0).all() and not m0.any()
    assert farthest_point_sample(torch.zeros(0, 5, 3), 4).shape == (0, 4)
