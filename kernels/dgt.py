"""Dynamic ground truth (DGT), paper eq. 1, computed per object from its contact buffer.

For object ``i`` with canonical points ``p`` (part frame) and buffer records ``q`` (part frame)::

    count_i(p) = #{q in buffer_i[:counts_i] : |p - q| < r}
    DGT_i(p)   = count_i(p) / (max_p' count_i(p') + eps)

The maximum is taken per object (the public implementation used one maximum over all objects, a
known defect). An object with no records scores zero everywhere. With a mask, masked-out points
score zero and are left out of the maximum.

:func:`dynamic_ground_truth` is brute force: every point against every valid record of its object
(two launches: counts + per-block maximum with one atomic per block, then normalisation).

A ``wp.HashGrid`` variant (records grouped by object, rebuilt per call) was removed: on an NVIDIA
H100 80GB HBM3 (warp 1.19.0, ``train/bench_kernels.py``, r = 0.1 m on ~0.6 m objects, N = 8192) it
was slower than brute force in every case, ms per call, brute force / hash grid / torch.cdist
reference: K=44 L=512 0.16 / 1.41 / 3.3; K=1024 L=512 1.02 / 41.5 / 74.6; K=44 L=4096
0.67 / 4.0 / 25.5; K=44 L=16384 2.46 / 10.1 / 101. (The 27 cells around a point hold most
records at this radius; a grid would only pay off for r small against the object's extent.)
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U

__all__ = ["dynamic_ground_truth"]

# Each thread scores this many points (register blocking: one buffer load serves 4 points).
_PPT = 4
_FAR = 1.0e30  # coordinates for padding/masked points: (1e30)^2 overflows to inf, never < r^2


@wp.func
def _pad_point(points: wp.array2d(dtype=wp.vec3), mask: wp.array2d(dtype=wp.bool), k: int, n: int) -> wp.vec3:
    far = wp.vec3(_FAR, _FAR, _FAR)
    if n >= points.shape[1]:
        return far
    if mask:
        if not mask[k, n]:
            return far
    return points[k, n]


@wp.func
def _hit(p: wp.vec3, q: wp.vec3, r2: float) -> int:
    d = p - q
    if wp.dot(d, d) < r2:
        return 1
    return 0


@wp.kernel
def _dgt_count_kernel(
    points: wp.array2d(dtype=wp.vec3),  # [K, N] part frame
    buffer: wp.array2d(dtype=wp.vec3),  # [K, L] part frame
    counts: wp.array(dtype=wp.int32),  # [K] valid records per object
    mask: wp.array2d(dtype=wp.bool),  # [K, N] or None
    r2: float,
    out_count: wp.array2d(dtype=wp.float32),  # [K, N] raw counts (as float)
    out_max: wp.array(dtype=wp.int32),  # [K] per-object max count (zeroed by the launcher)
):
    # Thread (k, blk, lane) scores the 4 points n = blk*4*B + lane + j*B, j < 4 (B = block_dim:
    # coalesced), of object k against all its valid records; the block's max count goes to
    # out_max[k] with one atomic.
    k, blk, lane = wp.tid()
    bd = wp.block_dim()
    n0 = blk * _PPT * bd + lane
    p0 = _pad_point(points, mask, k, n0)
    p1 = _pad_point(points, mask, k, n0 + bd)
    p2 = _pad_point(points, mask, k, n0 + 2 * bd)
    p3 = _pad_point(points, mask, k, n0 + 3 * bd)
    cnt = wp.min(counts[k], buffer.shape[1])
    c0 = int(0)
    c1 = int(0)
    c2 = int(0)
    c3 = int(0)
    for j in range(cnt):
        q = buffer[k, j]
        c0 += _hit(p0, q, r2)
        c1 += _hit(p1, q, r2)
        c2 += _hit(p2, q, r2)
        c3 += _hit(p3, q, r2)
    n_pts = points.shape[1]
    if n0 < n_pts:
        out_count[k, n0] = float(c0)
    if n0 + bd < n_pts:
        out_count[k, n0 + bd] = float(c1)
    if n0 + 2 * bd < n_pts:
        out_count[k, n0 + 2 * bd] = float(c2)
    if n0 + 3 * bd < n_pts:
        out_count[k, n0 + 3 * bd] = float(c3)
    m = wp.max(wp.max(c0, c1), wp.max(c2, c3))
    bm = wp.tile_max(wp.tile(m))[0]
    if lane == 0 and bm > 0:
        wp.atomic_max(out_max, k, bm)


@wp.kernel
def _dgt_normalise_kernel(
    counts_f: wp.array2d(dtype=wp.float32),  # [K, N] raw counts, normalised in place
    max_count: wp.array(dtype=wp.int32),  # [K]
    eps: float,
):
    # Thread (k, n) divides point n of object k by its object's maximum count (+ eps).
    k, n = wp.tid()
    counts_f[k, n] = counts_f[k, n] / (float(max_count[k]) + eps)


def _check_inputs(points, buffer, counts, mask):
    points = U.float3(points, "points", (None, None))
    K, N = points.shape[0], points.shape[1]
    buffer = U.float3(buffer, "buffer", (K, None))
    counts = U.int32(counts, "counts", (K,))
    if mask is not None:
        mask = U.boolean(mask, "mask", (K, N))
    dev = U.same_device(points, buffer, counts, mask)
    return points, buffer, counts, mask, dev


def dynamic_ground_truth(points, buffer, counts, radius: float, eps: float = 1e-6, mask=None) -> torch.Tensor:
    """Per-object normalised contact counts (paper eq. 1), brute force.

    Args:
        points: float32 [K, N, 3], each object's canonical points in its part frame.
        buffer: float32 [K, L, 3], contact records in the part frame; the first ``counts[k]`` of
            object k are valid (e.g. ``ContactBuffer.records``).
        counts: int32 [K], valid records per object (values above L are clamped to L).
        radius: r [m]; a record counts for a point when ``|p - q| < r`` (strict).
        eps: added to the per-object maximum count before dividing.
        mask: optional bool [K, N]; False points score 0 and do not take part in the maximum.

    Returns:
        float32 [K, N] scores in [0, 1) on the points' device; all zero for an object without records.
    """
    points, buffer, counts, mask, dev = _check_inputs(points, buffer, counts, mask)
    K, N = points.shape[0], points.shape[1]
    scores = torch.empty((K, N), dtype=torch.float32, device=dev)
    max_count = torch.zeros((K,), dtype=torch.int32, device=dev)
    if K == 0 or N == 0:
        return scores
    bd = U.tile_block_dim(dev)
    nblk = (N + _PPT * bd - 1) // (_PPT * bd)
    r2 = float(radius) * float(radius)
    U.launch(
        _dgt_count_kernel,
        (K, nblk, bd),
        [
            U.to_wp(points, wp.vec3),
            U.to_wp(buffer, wp.vec3),
            U.to_wp(counts),
            None if mask is None else U.to_wp(mask),
            r2,
            U.to_wp(scores),
            U.to_wp(max_count),
        ],
        dev,
        block_dim=bd,
        cuda_block_dim=U.CUDA_BLOCK,
    )
    U.launch(_dgt_normalise_kernel, (K, N), [U.to_wp(scores), U.to_wp(max_count), float(eps)], dev)
    return scores
