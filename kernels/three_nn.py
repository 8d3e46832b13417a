"""k nearest neighbours (k <= 3) for PointNet++ feature propagation, brute force.

Feature propagation interpolates coarse features onto the fine points from each fine point's 3
nearest coarse points. In torch that is a ``[B, N, S]`` distance matrix and a ``topk`` over it
(10 % of a Contact Predictor update on an H100, ``train/bench_cp.py --profile``); here one thread
per fine point scans the coarse points and keeps the k best in registers, so nothing of size
``N x S`` is written.

Semantics: for each query, the k smallest exact squared distances ``|q - p|^2`` in ascending
order with their indices (equal distances: the smaller index first); ``k <= S``.
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U

__all__ = ["three_nn"]


@wp.func
def keep_best3(d: float, i: int, d0: float, d1: float, d2: float, i0: int, i1: int, i2: int):
    """Insert candidate ``(d, i)`` into the ascending best three ``(d0, d1, d2)`` / ``(i0, i1, i2)``;
    strict comparisons: a candidate at an equal distance stays behind the ones already kept (scanned
    in index order, the smaller index first)."""
    if d < d2:
        if d < d1:
            d2 = d1
            i2 = i1
            if d < d0:
                d1 = d0
                i1 = i0
                d0 = d
                i0 = i
            else:
                d1 = d
                i1 = i
        else:
            d2 = d
            i2 = i
    return d0, d1, d2, i0, i1, i2


@wp.kernel
def _three_nn_kernel(
    query: wp.array2d(dtype=wp.vec3),  # [B, N] fine points
    ref: wp.array2d(dtype=wp.vec3),  # [B, S] coarse points
    k: int,
    dist2: wp.array3d(dtype=wp.float32),  # [B, N, k] out
    index: wp.array3d(dtype=wp.int32),  # [B, N, k] out
):
    # Thread (b, n) scans the S coarse points of cloud b for fine point n; the best three stay sorted.
    b, n = wp.tid()
    q = query[b, n]
    d0 = float(1.0e30)
    d1 = float(1.0e30)
    d2 = float(1.0e30)
    i0 = int(-1)
    i1 = int(-1)
    i2 = int(-1)
    for s in range(ref.shape[1]):
        v = ref[b, s] - q
        d0, d1, d2, i0, i1, i2 = keep_best3(wp.dot(v, v), s, d0, d1, d2, i0, i1, i2)
    dist2[b, n, 0] = d0
    index[b, n, 0] = i0
    if k > 1:
        dist2[b, n, 1] = d1
        index[b, n, 1] = i1
    if k > 2:
        dist2[b, n, 2] = d2
        index[b, n, 2] = i2


def three_nn(query, ref, k: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` (1..3) nearest ``ref`` points of every ``query`` point, per cloud.

    Args:
        query: float32 [B, N, 3] points to interpolate onto.
        ref: float32 [B, S, 3] points that carry the features, S >= k.
        k: neighbours per query point (1, 2 or 3).

    Returns:
        (dist2 float32 [B, N, k] ascending squared distances, index int32 [B, N, k]). No gradient
        flows through ``dist2`` (the interpolation weights of PointNet++ need none).
    """
    q = U.float3(query, "query", (None, None))
    r = U.float3(ref, "ref", (q.shape[0], None))
    if not 1 <= int(k) <= 3:
        raise ValueError(f"three_nn: k must be 1, 2 or 3, got {k}")
    if r.shape[1] < k:
        raise ValueError(f"three_nn: k={k} neighbours asked from clouds of {r.shape[1]} reference points")
    dev = U.same_device(q, r)
    B, N = q.shape[0], q.shape[1]
    dist2 = torch.empty((B, N, int(k)), dtype=torch.float32, device=dev)
    index = torch.empty((B, N, int(k)), dtype=torch.int32, device=dev)
    if B and N:
        U.launch(_three_nn_kernel, (B, N),
                 [U.to_wp(q, wp.vec3), U.to_wp(r, wp.vec3), int(k), U.to_wp(dist2), U.to_wp(index)], dev)
    return dist2, index
