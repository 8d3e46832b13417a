"""Ball query kernel against a NumPy twin (CPU Warp)."""

import numpy as np
import pytest
import torch

from warp_afford.kernels.ball_query import ball_query


def numpy_ball_query(radius, nsample, xyz, centers):
    B, S = centers.shape[:2]
    out = np.zeros((B, S, nsample), dtype=np.int64)
    for b in range(B):
        for s in range(S):
            d2 = ((xyz[b] - centers[b, s]) ** 2).sum(-1)
            inside = np.nonzero(d2 <= radius * radius)[0][:nsample]
            first = inside[0] if len(inside) else int(np.argmin(d2))
            row = np.full(nsample, first)
            row[: len(inside)] = inside
            out[b, s] = row
    return out


@pytest.mark.parametrize("n, s, k, r", [(200, 16, 8, 0.2), (64, 64, 32, 0.5), (1, 3, 4, 0.1), (50, 5, 50, 10.0)])
def test_matches_numpy(n, s, k, r):
    g = np.random.default_rng(n + s)
    xyz = g.random((2, n, 3)).astype(np.float32)
    centers = np.concatenate([xyz[:, : min(s, n)], g.random((2, max(0, s - n), 3)).astype(np.float32)], 1)
    got = ball_query(r, k, torch.from_numpy(xyz), torch.from_numpy(centers)).numpy()
    np.testing.assert_array_equal(got, numpy_ball_query(r, k, xyz, centers))


def test_empty_ball_takes_the_nearest_point_and_padding_repeats_the_first():
    xyz = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [1.05, 0, 0]]])
    centers = torch.tensor([[[5.0, 0, 0], [1.0, 0, 0]]])
    got = ball_query(0.1, 3, xyz, centers)
    assert got[0, 0].tolist() == [2, 2, 2]  # nobody within 0.1 of x=5: the nearest point
    assert got[0, 1].tolist() == [1, 2, 1]  # two inside, padded with the first


def test_agrees_with_the_torch_reference_of_the_predictor():
    from warp_afford.affordance.predictor import ball_query_torch

    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(3, 300, 3, generator=g)
    centers = xyz[:, ::10]
    np.testing.assert_array_equal(ball_query(0.15, 16, xyz, centers).long().numpy(),
                                  ball_query_torch(0.15, 16, xyz, centers).numpy())


def test_bad_input():
    with pytest.raises(ValueError, match="nsample must be >= 1"):
        ball_query(0.1, 0, torch.rand(1, 4, 3), torch.rand(1, 2, 3))
    with pytest.raises(ValueError, match="no points"):
        ball_query(0.1, 2, torch.rand(1, 0, 3), torch.rand(1, 2, 3))


def test_ball_query_radius_is_inclusive():
    from warp_afford.kernels import ball_query
    xyz = torch.tensor([[[0.0, 0, 0], [0.5, 0, 0], [0.25, 0, 0]]])
    got = ball_query(0.5, 3, xyz, xyz[:, :1])  # 0.5^2 == r^2 exactly (binary exact)
    assert got[0, 0].tolist() == [0, 1, 2]
