"""Ball query (radius grouping) for PointNet++: the first ``nsample`` points within a radius.

Semantics (the reference CUDA op, and ``warp_afford.affordance.predictor.ball_query_torch``): for
each centre, the indices of the points with ``|p - c|^2 <= r^2`` in ascending index order, at most
``nsample``; a ball with fewer points is padded with its first index; a ball with no point at all
(only possible for centres that are not cloud points) gets the nearest point. Distances are the
exact squared differences (no ``a^2 + b^2 - 2ab`` expansion).
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U

__all__ = ["ball_query"]


@wp.kernel
def _ball_query_kernel(
    xyz: wp.array2d(dtype=wp.vec3),  # [B, N] points
    centers: wp.array2d(dtype=wp.vec3),  # [B, S] query centres
    r2: float,
    nsample: int,
    out: wp.array3d(dtype=wp.int32),  # [B, S, nsample]
):
    # Thread (b, s) scans the N points of cloud b in index order for centre s.
    b, s = wp.tid()
    c = centers[b, s]
    n_pts = xyz.shape[1]
    count = int(0)
    best = int(0)
    best_d = float(1.0e30)
    for n in range(n_pts):
        d = xyz[b, n] - c
        d2 = wp.dot(d, d)
        if d2 < best_d:
            best_d = d2
            best = n
        if d2 <= r2:
            out[b, s, count] = n
            count += 1
            if count == nsample:
                break
    first = best
    if count > 0:
        first = out[b, s, 0]
    for k in range(count, nsample):
        out[b, s, k] = first


def ball_query(radius: float, nsample: int, xyz, centers) -> torch.Tensor:
    """int32 [B, S, nsample] neighbour indices of ``centers`` [B, S, 3] in ``xyz`` [B, N, 3].

    The signature matches ``ContactPredictor(ball_query_fn=...)``.
    """
    pts = U.float3(xyz, "xyz", (None, None))
    ctr = U.float3(centers, "centers", (pts.shape[0], None))
    if nsample < 1:
        raise ValueError(f"nsample must be >= 1, got {nsample}")
    if pts.shape[1] == 0:
        raise ValueError("ball_query: the clouds have no points")
    dev = U.same_device(pts, ctr)
    B, S = ctr.shape[0], ctr.shape[1]
    out = torch.empty((B, S, int(nsample)), dtype=torch.int32, device=dev)
    if B and S:
        U.launch(_ball_query_kernel, (B, S),
                 [U.to_wp(pts, wp.vec3), U.to_wp(ctr, wp.vec3), float(radius) ** 2, int(nsample), U.to_wp(out)], dev)
    return out
