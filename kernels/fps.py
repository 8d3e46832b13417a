"""Farthest point sampling, one thread block per cloud.

Greedy FPS: start at index ``start``; then repeatedly take the point whose squared distance to the
chosen set is largest. Ties go to the lowest index (the same choice as ``numpy.argmax`` over the
running minimum distances, initialised to +inf), so the order equals a NumPy greedy FPS in float32
up to floating-point differences in the squared distances.

Ragged clouds: only the first ``valid_counts[b]`` points of cloud b are candidates. When
``num_samples`` exceeds that count the remaining output slots repeat the chosen indices cyclically
(slot j >= m gets slot ``j % m``'s index, m = min(num_samples, valid count)), and the returned mask
is False there. A cloud with no valid point returns index 0 everywhere with an all-False mask.
A ``start`` outside a cloud's valid range starts that cloud at index 0.
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U

__all__ = ["farthest_point_sample", "gather_points"]

_BIG_INDEX = 2147483647


@wp.kernel
def _fps_kernel(
    points: wp.array2d(dtype=wp.vec3),  # [B, N]
    valid_counts: wp.array(dtype=wp.int32),  # [B] or None (all N valid)
    start: int,
    num_samples: int,
    min_dist: wp.array2d(dtype=wp.float32),  # [B, N] scratch
    out_idx: wp.array2d(dtype=wp.int32),  # [B, S]
    out_unique: wp.array2d(dtype=wp.bool),  # [B, S]
):
    # Block b (threads lane = 0..block_dim-1) samples cloud b: each lane owns the points
    # i = lane, lane + block_dim, ...; per step a block-wide max (distance), then a block-wide min
    # (index among the lanes that hold that max) picks the next point.
    b, lane = wp.tid()
    bd = wp.block_dim()
    n = points.shape[1]
    if valid_counts:
        n = wp.clamp(valid_counts[b], 0, n)
    if n > 0:  # uniform across the block
        cur = start
        if cur < 0 or cur >= n:
            cur = 0
        m = wp.min(num_samples, n)
        for i in range(lane, n, bd):
            min_dist[b, i] = float(wp.inf)
        if lane == 0:
            out_idx[b, 0] = cur
        for j in range(1, m):
            p = points[b, cur]
            best_d = float(-1.0)
            best_i = int(_BIG_INDEX)
            for i in range(lane, n, bd):
                d = points[b, i] - p
                md = wp.min(min_dist[b, i], wp.dot(d, d))
                min_dist[b, i] = md
                if md > best_d:
                    best_d = md
                    best_i = i
            bmax = wp.tile_max(wp.tile(best_d))[0]
            cand = int(_BIG_INDEX)
            if best_d == bmax:
                cand = best_i
            cur = wp.tile_min(wp.tile(cand))[0]
            if lane == 0:
                out_idx[b, j] = cur
        if lane == 0:
            for j in range(num_samples):
                if j >= m:
                    out_idx[b, j] = out_idx[b, j % m]
                out_unique[b, j] = j < m
    else:
        if lane == 0:
            for j in range(num_samples):
                out_idx[b, j] = 0
                out_unique[b, j] = False


@wp.func
def _lexmax(a: wp.vec2, b: wp.vec2) -> wp.vec2:
    # (distance, -index): larger distance wins, ties go to the larger -index (the lower index)
    if a[0] > b[0]:
        return a
    if b[0] > a[0]:
        return b
    if a[1] >= b[1]:
        return a
    return b


@wp.kernel(module="unique")  # own module: a CUDA build problem here cannot take _fps_kernel down with it
def _fps_kernel_lex(
    points: wp.array2d(dtype=wp.vec3),  # [B, N], N < 2^24 (indices exact in float32)
    valid_counts: wp.array(dtype=wp.int32),  # [B] or None (all N valid)
    start: int,
    num_samples: int,
    min_dist: wp.array2d(dtype=wp.float32),  # [B, N] scratch
    out_idx: wp.array2d(dtype=wp.int32),  # [B, S]
    out_unique: wp.array2d(dtype=wp.bool),  # [B, S]
):
    # Same as _fps_kernel (block b samples cloud b, lanes stride over its points), with one
    # block-wide reduction per step over (distance, -index) pairs instead of a max then a min.
    b, lane = wp.tid()
    bd = wp.block_dim()
    n = points.shape[1]
    if valid_counts:
        n = wp.clamp(valid_counts[b], 0, n)
    if n > 0:  # uniform across the block
        cur = start
        if cur < 0 or cur >= n:
            cur = 0
        m = wp.min(num_samples, n)
        for i in range(lane, n, bd):
            min_dist[b, i] = float(wp.inf)
        if lane == 0:
            out_idx[b, 0] = cur
        for j in range(1, m):
            p = points[b, cur]
            best = wp.vec2(-1.0, -2.0e9)
            for i in range(lane, n, bd):
                d = points[b, i] - p
                md = wp.min(min_dist[b, i], wp.dot(d, d))
                min_dist[b, i] = md
                if md > best[0]:
                    best = wp.vec2(md, -float(i))
            win = wp.tile_reduce(_lexmax, wp.tile(best, preserve_type=True))[0]
            cur = int(-win[1])
            if lane == 0:
                out_idx[b, j] = cur
        if lane == 0:
            for j in range(num_samples):
                if j >= m:
                    out_idx[b, j] = out_idx[b, j % m]
                out_unique[b, j] = j < m
    else:
        if lane == 0:
            for j in range(num_samples):
                out_idx[b, j] = 0
                out_unique[b, j] = False


def farthest_point_sample(points, num_samples: int, start: int = 0, valid_counts=None, return_mask: bool = False,
                          block_dim: int | None = None, impl: str = "two_pass"):
    """Greedy farthest point sampling per cloud.

    Args:
        points: float32 [B, N, 3] (any frame).
        num_samples: S >= 1, samples per cloud.
        start: index of the first sample in every cloud.
        valid_counts: optional int32 [B]; only the first ``valid_counts[b]`` points are candidates.
        return_mask: also return the bool [B, S] mask of unique samples (False on the cyclic
            repeats used when S exceeds the valid count).
        block_dim: threads per cloud on CUDA (default 512 for N <= 8192, else 1024; the CPU uses 1).
        impl: ``"two_pass"`` (default: a block max of the distances, then a block min of the
            indices holding it; measured on an H100) or ``"lex"`` (one block reduction per step over
            (distance, -index) pairs, N < 2^24; same result on the CPU, not yet run on CUDA).

    Returns:
        int32 [B, S] indices into dim 1 of ``points`` (and the mask if ``return_mask``).
    """
    points = U.float3(points, "points", (None, None))
    B, N = points.shape[0], points.shape[1]
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    if valid_counts is not None:
        valid_counts = U.int32(valid_counts, "valid_counts", (B,))
    dev = U.same_device(points, valid_counts)
    idx = torch.empty((B, num_samples), dtype=torch.int32, device=dev)
    uniq = torch.empty((B, num_samples), dtype=torch.bool, device=dev)
    if N == 0:
        return (idx.zero_(), uniq.zero_()) if return_mask else idx.zero_()
    if B > 0:
        scratch = torch.empty((B, N), dtype=torch.float32, device=dev)
        if dev.type == "cpu":
            bd = 1
        elif block_dim is None:
            bd = 512 if N <= 8192 else 1024  # H100: fastest for 8192 / 16384 points (train/bench_kernels.py)
        else:
            bd = int(block_dim)
        if impl not in ("lex", "two_pass"):
            raise ValueError(f"impl must be 'lex' or 'two_pass', got {impl!r}")
        kernel = _fps_kernel_lex if (impl == "lex" and N < (1 << 24)) else _fps_kernel
        U.launch(
            kernel,
            (B, bd),
            [
                U.to_wp(points, wp.vec3),
                None if valid_counts is None else U.to_wp(valid_counts),
                int(start),
                int(num_samples),
                U.to_wp(scratch),
                U.to_wp(idx),
                U.to_wp(uniq),
            ],
            dev,
            block_dim=bd,
        )
    return (idx, uniq) if return_mask else idx


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values[b, idx[b, j]]`` for values [B, N, ...] and idx [B, S] -> [B, S, ...] (torch gather)."""
    idx = idx.long()
    view = idx.reshape(idx.shape + (1,) * (values.dim() - 2)).expand(idx.shape + values.shape[2:])
    return torch.gather(values, 1, view)
