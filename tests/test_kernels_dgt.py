"""DGT kernels (paper eq. 1) against a NumPy twin, CPU Warp."""

import numpy as np
import pytest
import torch

from warp_afford.kernels import dynamic_ground_truth


def dgt_numpy(points, buffer, counts, radius, eps=1e-6, mask=None):
    """Twin of eq. 1 with the maximum per object; float32 squared distances, strict '<'."""
    K, N = points.shape[:2]
    out = np.zeros((K, N), np.float32)
    r2 = np.float32(radius * radius)
    for k in range(K):
        q = buffer[k, : min(int(counts[k]), buffer.shape[1])]
        d = points[k][:, None, :] - q[None, :, :]
        d2 = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]).astype(np.float32)
        c = (d2 < r2).sum(1).astype(np.float32)
        if mask is not None:
            c[~mask[k]] = 0.0
        out[k] = c / (np.float32(c.max(initial=0.0)) + np.float32(eps))
    return out


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(0)
    K, N, L = 5, 300, 40
    pts = rng.uniform(-0.3, 0.3, (K, N, 3)).astype(np.float32)
    buf = rng.uniform(-0.3, 0.3, (K, L, 3)).astype(np.float32)
    counts = np.array([0, 1, 7, 40, 55], np.int32)  # empty, one, partial, full, > L (clamped)
    return pts, buf, counts


def _t(*a):
    return [torch.from_numpy(np.ascontiguousarray(x)) for x in a]


def test_random_against_numpy(case):
    pts, buf, counts = case
    got = dynamic_ground_truth(*_t(pts, buf, counts), 0.1).numpy()
    ref = dgt_numpy(pts, buf, counts, 0.1)
    assert got.shape == (5, 300) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7)
    assert np.all(got[0] == 0.0)  # object without records
    # per-object normalisation: every object with a hit peaks at ~1 (a global max would not)
    for k in range(1, 5):
        assert abs(got[k].max() - 1.0) < 1e-5


def test_mask(case):
    pts, buf, counts = case
    rng = np.random.default_rng(1)
    mask = rng.random(pts.shape[:2]) < 0.5
    got = dynamic_ground_truth(*_t(pts, buf, counts), 0.1, mask=torch.from_numpy(mask)).numpy()
    np.testing.assert_allclose(got, dgt_numpy(pts, buf, counts, 0.1, mask=mask), rtol=1e-6, atol=1e-7)
    assert np.all(got[~mask] == 0.0)


def test_one_record_outside_radius_and_eps():
    pts = np.array([[[0, 0, 0], [0.05, 0, 0], [0.5, 0, 0], [0.0999, 0, 0]]], np.float32)
    buf = np.zeros((1, 4, 3), np.float32)
    buf[0, 0] = [0.0, 0.0, 0.0]
    buf[0, 1:] = [5.0, 5.0, 5.0]  # slots beyond counts must be ignored
    got = dynamic_ground_truth(*_t(pts, buf, np.array([1], np.int32)), 0.1, eps=0.5).numpy()
    np.testing.assert_allclose(got[0], [1 / 1.5, 1 / 1.5, 0.0, 1 / 1.5], rtol=1e-6)
    # all records outside the radius -> all zero (max 0)
    far = np.full((1, 4, 3), 3.0, np.float32)
    assert np.all(dynamic_ground_truth(*_t(pts, far, np.array([4], np.int32)), 0.1).numpy() == 0.0)


def test_many_records_against_numpy():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.2, 0.2, (3, 200, 3)).astype(np.float32)
    buf = rng.normal(0.0, 0.05, (3, 500, 3)).astype(np.float32)
    counts = np.array([500, 250, 3], np.int32)
    got = dynamic_ground_truth(*_t(pts, buf, counts), 0.05).numpy()
    np.testing.assert_allclose(got, dgt_numpy(pts, buf, counts, 0.05), rtol=1e-6, atol=1e-7)


def test_shape_validation():
    with pytest.raises(ValueError):
        dynamic_ground_truth(torch.zeros(2, 3, 3), torch.zeros(3, 4, 3), torch.zeros(2, dtype=torch.int32), 0.1)


# ------------------------------------------------------------------------------------------------
# Max-affordance point and MPR (kernels/affordance_point.py)
# ------------------------------------------------------------------------------------------------

from warp_afford.kernels import max_affordance_point, mpr_reward  # noqa: E402


def max_point_numpy(points, scores, valid=None, delta=0.1):
    E = points.shape[0]
    out = np.zeros((E, 3), np.float32)
    for e in range(E):
        v = np.ones(points.shape[1], bool) if valid is None else valid[e]
        if not v.any():
            continue
        sel = v & (scores[e] >= scores[e][v].max() - np.float32(delta))
        out[e] = points[e][sel].mean(0)  # divided by the number selected, not by N
    return out


def test_max_affordance_point_divides_by_selected():
    pts = np.array([[[1, 0, 0], [3, 0, 0], [100, 100, 100], [0, 0, 0]]], np.float32)
    sc = np.array([[0.95, 1.0, 0.2, 0.0]], np.float32)
    got, cnt = max_affordance_point(torch.from_numpy(pts), torch.from_numpy(sc), return_count=True)
    np.testing.assert_allclose(got.numpy(), [[2.0, 0.0, 0.0]], rtol=1e-6)  # (1+3)/2, not (1+3)/4
    assert cnt.tolist() == [2]


def test_max_affordance_point_random_valid_and_empty():
    rng = np.random.default_rng(3)
    E, N = 6, 257
    pts = rng.normal(size=(E, N, 3)).astype(np.float32)
    sc = rng.random((E, N)).astype(np.float32)
    valid = rng.random((E, N)) < 0.7
    valid[5] = False  # no valid point -> zeros
    got = max_affordance_point(torch.from_numpy(pts), torch.from_numpy(sc), torch.from_numpy(valid), delta=0.2)
    np.testing.assert_allclose(got.numpy(), max_point_numpy(pts, sc, valid, 0.2), rtol=1e-5, atol=1e-6)
    assert np.all(got[5].numpy() == 0.0)


def test_mpr_reward_doubles_at_threshold():
    near = np.float32(0.1)
    tip = np.array([[near, 0, 0], [np.nextafter(near, np.float32(1)), 0, 0], [0, 0, 0], [0, 0.6, 0.8]], np.float32)
    got = mpr_reward(torch.from_numpy(tip), torch.zeros(4, 3), near=0.1).numpy()
    d = np.linalg.norm(tip.astype(np.float64), axis=1)
    base = (1.0 / (1.0 + d * d)) ** 2
    np.testing.assert_allclose(got, base * np.array([2, 1, 2, 1]), rtol=1e-6)


def test_dgt_ragged_tail_n_not_multiple_of_4():
    from warp_afford.kernels import dynamic_ground_truth
    rng = np.random.default_rng(0)
    for N in (1, 2, 3, 5, 7, 301):
        pts = rng.uniform(0.5, 0.8, (2, N, 3)).astype(np.float32)  # points away from the origin
        buf = rng.normal(0, 0.02, (2, 30, 3)).astype(np.float32)  # records around the origin
        buf[:, :5] = pts[:, :1] + 0.01  # and a few near point 0
        counts = np.array([30, 30], np.int32)
        got = dynamic_ground_truth(*(torch.from_numpy(x) for x in (pts, buf, counts)), 0.1).numpy()
        np.testing.assert_allclose(got, dgt_numpy(pts, buf, counts, 0.1), rtol=1e-6, atol=1e-7)


def test_dgt_empty_shapes():
    from warp_afford.kernels import dynamic_ground_truth
    assert dynamic_ground_truth(torch.zeros(0, 5, 3), torch.zeros(0, 4, 3), torch.zeros(0, dtype=torch.int32), 0.1).shape == (0, 5)
    assert dynamic_ground_truth(torch.zeros(2, 0, 3), torch.zeros(2, 4, 3), torch.zeros(2, dtype=torch.int32), 0.1).shape == (2, 0)
    z = dynamic_ground_truth(torch.rand(2, 6, 3), torch.zeros(2, 0, 3), torch.tensor([3, 0], dtype=torch.int32), 0.1)
    assert (z == 0).all()
