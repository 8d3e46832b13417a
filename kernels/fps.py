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


def farthest_point_sample(points, num_samples: int, start: int = 0, valid_counts=None, return_mask: bool = False,
                          block_dim: int | None = None):
    """Greedy farthest point sampling per cloud.

    Each step takes two block reductions: a max of the lanes' best distances, then a min of the
    indices that hold it. This two-pass step was measured faster than a lexicographic
    single-reduction variant (one block reduction over (distance, -index) pairs; since removed) on
    an NVIDIA H100 80GB HBM3 (warp 1.19.0, ``train/bench_kernels.py``), B=352, S=2048: N=8192
    15.7 ms vs 17.4 ms at block 512, N=16384 33.1 ms vs 37.9 ms at block 1024; at block 256 the
    two were about equal.

    Args:
        points: float32 [B, N, 3] (any frame).
        num_samples: S >= 1, samples per cloud.
        start: index of the first sample in every cloud.
        valid_counts: optional int32 [B]; only the first ``valid_counts[b]`` points are candidates.
        return_mask: also return the bool [B, S] mask of unique samples (False on the cyclic
            repeats used when S exceeds the valid count).
        block_dim: threads per cloud on CUDA (default 512 for N <= 8192, else 1024; the CPU uses 1).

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
        if block_dim is None:
            cuda_bd = 512 if N <= 8192 else 1024  # H100: fastest for 8192 / 16384 points (train/bench_kernels.py)
        else:
            cuda_bd = int(block_dim)
        bd = 1 if dev.type == "cpu" else cuda_bd
        U.launch(
            _fps_kernel,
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
            cuda_block_dim=cuda_bd,
        )
    return (idx, uniq) if return_mask else idx


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values[b, idx[b, j]]`` for values [B, N, ...] and idx [B, S] -> [B, S, ...] (torch gather)."""
    idx = idx.long()
    view = idx.reshape(idx.shape + (1,) * (values.dim() - 2)).expand(idx.shape + values.shape[2:])
    return torch.gather(values, 1, view)
