"""Part-aware score transfer (canonical scored clouds -> observed points) against a NumPy twin (CPU Warp)."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from warp_afford.kernels import transfer_scores


def numpy_transfer(points, is_part, ids, base_pose, part_pose, ref, ref_part, ref_scores, k, eps=1e-8):
    E, N = is_part.shape
    out = np.zeros((E, N))
    for e in range(E):
        o = ids[e]
        for n in range(N):
            pose = part_pose[e] if is_part[e, n] else base_pose[e]
            R = Rotation.from_quat(pose[3:7].astype(np.float64)).as_matrix()
            q = R.T @ (points[e, n].astype(np.float64) - pose[:3])
            same = np.flatnonzero(ref_part[o] == is_part[e, n])
            if not len(same):
                continue
            d2 = ((ref[o, same].astype(np.float64) - q) ** 2).sum(-1)
            best = same[np.argsort(d2, kind="stable")[:k]]
            w = 1.0 / (np.sqrt(((ref[o, best] - q) ** 2).sum(-1)) + eps)
            out[e, n] = (w * ref_scores[o, best]).sum() / w.sum()
    return out


def random_pose(g, n):
    q = Rotation.random(n, random_state=int(g.integers(1 << 30))).as_quat()
    return np.concatenate([g.normal(0, 0.5, (n, 3)), q], 1).astype(np.float32)


@pytest.mark.parametrize("E, N, K, S, k", [(5, 40, 3, 64, 3), (3, 17, 2, 5, 2), (2, 9, 1, 2, 3), (1, 1, 1, 1, 1)])
def test_matches_numpy(E, N, K, S, k):
    g = np.random.default_rng(100 * E + S)
    ref = g.random((K, S, 3)).astype(np.float32)
    ref_part = g.random((K, S)) < 0.5
    ref_part[:, 0] = False
    if S > 1:
        ref_part[:, 1] = True
    ref_scores = g.random((K, S)).astype(np.float32)
    ids = g.integers(0, K, E).astype(np.int32)
    base, part = random_pose(g, E), random_pose(g, E)
    is_part = g.random((E, N)) < 0.5
    # observed points near canonical ones, posed with their part's pose (+ noise)
    pick = g.integers(0, S, (E, N))
    local = ref[ids[:, None], pick] + g.normal(0, 0.02, (E, N, 3)).astype(np.float32)
    pts = np.empty((E, N, 3), np.float32)
    for e in range(E):
        for n in range(N):
            pose = part[e] if is_part[e, n] else base[e]
            pts[e, n] = Rotation.from_quat(pose[3:7]).apply(local[e, n]) + pose[:3]
    got = transfer_scores(*(torch.from_numpy(a) for a in (pts, is_part, ids, base, part, ref, ref_part, ref_scores)),
                          k=k)
    want = numpy_transfer(pts, is_part, ids, base, part, ref, ref_part, ref_scores, k)
    assert got.shape == (E, N) and got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-4, atol=1e-5)


def test_coincident_point_takes_its_score_and_labels_never_mix():
    ref = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.0, 0, 0], [5.0, 0, 0]]])
    ref_part = torch.tensor([[False, False, True, True]])
    scores = torch.tensor([[0.2, 0.6, 0.9, 0.1]])
    ident = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1]])
    moved = torch.tensor([[1.0, 2.0, 3.0, 0, 0, 0, 1]])  # the part translated by (1, 2, 3)
    pts = torch.tensor([[[0.0, 0, 0], [1.0, 2.0, 3.0], [0.0, 0, 0]]])
    is_part = torch.tensor([[False, True, True]])
    out = transfer_scores(pts, is_part, torch.zeros(1, dtype=torch.int32), ident, moved, ref, ref_part, scores, k=1)
    # base point at the origin: base ref 0 (0.2), not the coincident part ref 2; part point at the
    # moved part's origin: part ref 2 (0.9); part point at the world origin = (-1, -2, -3) in the
    # part frame: nearest part ref is still 2 (ref 3 is farther), never the base refs
    torch.testing.assert_close(out, torch.tensor([[0.2, 0.9, 0.9]]))
    out3 = transfer_scores(pts, is_part, torch.zeros(1, dtype=torch.int32), ident, moved, ref, ref_part, scores, k=3)
    assert out3[0, 0] == pytest.approx(0.2, abs=1e-6)  # distance 0 dominates the weights
    assert out3[0, 1] == pytest.approx(0.9, abs=1e-6)


def test_no_same_label_points_scores_zero_and_empty_inputs():
    ref = torch.rand(1, 4, 3)
    ref_part = torch.zeros(1, 4, dtype=torch.bool)  # no moving-part points at all
    scores = torch.ones(1, 4)
    pose = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1]])
    out = transfer_scores(torch.rand(1, 2, 3), torch.tensor([[True, False]]), torch.zeros(1, dtype=torch.int32),
                          pose, pose, ref, ref_part, scores)
    assert out[0, 0] == 0.0 and out[0, 1] == pytest.approx(1.0)
    empty = transfer_scores(torch.zeros(1, 0, 3), torch.zeros(1, 0, dtype=torch.bool), torch.zeros(1, dtype=torch.int32),
                            pose, pose, ref, ref_part, scores)
    assert empty.shape == (1, 0)
    none = transfer_scores(torch.zeros(0, 5, 3), torch.zeros(0, 5, dtype=torch.bool), torch.zeros(0, dtype=torch.int32),
                           torch.zeros(0, 7), torch.zeros(0, 7), ref, ref_part, scores)
    assert none.shape == (0, 5)


def test_bad_inputs_name_the_argument():
    pose = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1]])
    args = [torch.rand(1, 2, 3), torch.zeros(1, 2, dtype=torch.bool), torch.zeros(1, dtype=torch.int32), pose, pose,
            torch.rand(1, 4, 3), torch.zeros(1, 4, dtype=torch.bool), torch.ones(1, 4)]
    with pytest.raises(ValueError, match="k must be 1, 2 or 3, got 4"):
        transfer_scores(*args, k=4)
    bad = list(args)
    bad[7] = torch.ones(1, 5)
    with pytest.raises(ValueError, match=r"ref_scores: expected shape \[1, 4\], got \[1, 5\]"):
        transfer_scores(*bad)
    bad = list(args)
    bad[3] = torch.zeros(2, 7)
    with pytest.raises(ValueError, match=r"base_pose: expected shape \[1, 7\]"):
        transfer_scores(*bad)
    for oid in (1, -1):  # one canonical cloud: only object 0 exists
        bad = list(args)
        bad[2] = torch.full((1,), oid, dtype=torch.int32)
        with pytest.raises(ValueError, match=rf"object_ids must lie in \[0, 1\).*got values in \[{oid}, {oid}\]"):
            transfer_scores(*bad)


def test_out_argument_strided_inputs_and_ties():
    """The env's call: scores a column slice of a wider tensor, poses views of [E, 2, 7], out= given;
    equidistant neighbours: the smaller index first (k=1), equal weights (k=2)."""
    ref = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0], [0.0, 3, 0], [9.0, 9, 9]]])
    ref_part = torch.zeros(1, 4, dtype=torch.bool)
    wide = torch.tensor([[0.1, 0.3, 0.7, 0.9, 0.5, 0.5]])  # only the first 4 columns are the refs' scores
    poses = torch.tensor([[[0.0, 0, 0, 0, 0, 0, 1], [5.0, 5, 5, 0, 0, 0, 1]]])  # [E, 2, 7]
    pts = torch.zeros(1, 1, 3)
    out = torch.full((1, 1), -1.0)
    for k, want in ((1, 0.1), (2, 0.2)):
        got = transfer_scores(pts, torch.zeros(1, 1, dtype=torch.bool), torch.zeros(1, dtype=torch.int32),
                              poses[:, 0], poses[:, 1], ref, ref_part, wide[:, :4], k=k, out=out)
        assert got is out and out[0, 0].item() == pytest.approx(want, abs=1e-6)
    with pytest.raises(ValueError, match="out must be a contiguous float32 tensor"):
        transfer_scores(pts, torch.zeros(1, 1, dtype=torch.bool), torch.zeros(1, dtype=torch.int32), poses[:, 0],
                        poses[:, 1], ref, ref_part, wide[:, :4], out=torch.zeros(1, 1, dtype=torch.float64))
