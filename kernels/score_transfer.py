"""Per-object affordance scores carried onto observed points (ray-cast clouds), part-aware.

The Contact Predictor scores each object's canonical cloud (base points in the object frame,
moving-part points in the part frame) once per update. A ray-cast cloud samples other surface
points every step. Each observed point is mapped back into its own part's canonical frame (the
base's pose for base points, the moving part's pose for part points) and takes the
inverse-distance-weighted score of its ``k`` nearest canonical points of the same part, as
PointNet++'s feature propagation interpolates. The per-step cost is one brute-force scan of one
object's canonical points per observed point, against a PointNet++ forward pass per env.

Semantics (the NumPy twin in ``tests/test_kernels_score_transfer.py``): neighbours are the ``k``
smallest squared distances among the canonical points whose part label equals the observed
point's (equal distances: the smaller index first); weights ``1 / (|q - p| + eps)`` normalised
to sum 1; fewer than ``k`` same-label points: those there are; none: score 0.
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U
from .three_nn import keep_best3

__all__ = ["transfer_scores"]


@wp.kernel
def _transfer_scores_kernel(
    points: wp.array2d(dtype=wp.vec3),  # [E, N] observed points, frame F
    point_is_part: wp.array2d(dtype=wp.bool),  # [E, N] on the moving part
    object_ids: wp.array(dtype=wp.int32),  # [E]
    base_pose: wp.array(dtype=wp.transform),  # [E] object (base) frame -> F
    part_pose: wp.array(dtype=wp.transform),  # [E] moving-part frame -> F
    ref_points: wp.array2d(dtype=wp.vec3),  # [K, S] base: object frame, part: part frame
    ref_is_part: wp.array2d(dtype=wp.bool),  # [K, S]
    ref_scores: wp.array2d(dtype=wp.float32),  # [K, S]
    k: int,
    eps: float,
    out: wp.array2d(dtype=wp.float32),  # [E, N]
):
    # Thread (e, n): observed point n of env e, moved into its part's canonical frame, scans the
    # canonical points of env e's object with the same part label and keeps the best k (<= 3) sorted.
    e, n = wp.tid()
    o = object_ids[e]
    on_part = point_is_part[e, n]
    pose = base_pose[e]
    if on_part:
        pose = part_pose[e]
    q = wp.transform_point(wp.transform_inverse(pose), points[e, n])
    d0 = float(1.0e30)
    d1 = float(1.0e30)
    d2 = float(1.0e30)
    i0 = int(-1)
    i1 = int(-1)
    i2 = int(-1)
    found = int(0)
    for s in range(ref_points.shape[1]):
        if ref_is_part[o, s] == on_part:
            found += 1
            v = ref_points[o, s] - q
            d0, d1, d2, i0, i1, i2 = keep_best3(wp.dot(v, v), s, d0, d1, d2, i0, i1, i2)
    m = wp.min(found, k)
    num = float(0.0)
    den = float(0.0)
    if m > 0:
        w = 1.0 / (wp.sqrt(d0) + eps)
        num += w * ref_scores[o, i0]
        den += w
    if m > 1:
        w = 1.0 / (wp.sqrt(d1) + eps)
        num += w * ref_scores[o, i1]
        den += w
    if m > 2:
        w = 1.0 / (wp.sqrt(d2) + eps)
        num += w * ref_scores[o, i2]
        den += w
    if m > 0:
        out[e, n] = num / den
    else:
        out[e, n] = 0.0


def transfer_scores(points, point_is_part, object_ids, base_pose, part_pose, ref_points, ref_is_part, ref_scores,
                    k: int = 3, eps: float = 1.0e-8, out=None, check_ids: bool = True) -> torch.Tensor:
    """Scores of observed points from their object's canonical scored cloud (see the module doc).

    Args:
        points: float32 [E, N, 3] observed points in a frame F (e.g. world).
        point_is_part: bool [E, N], True on the moving part.
        object_ids: int32 [E], object of each env (row of the ``ref_*`` tensors, in [0, K)). Checked on
            a CPU device unless ``check_ids=False``; on CUDA the check would need a host
            synchronisation per call, so callers validate the ids once (the env's come from its
            scene's world -> object map, and the per-step caller passes ``check_ids=False``).
        base_pose: float32 [E, 7] (p, q xyzw) object base frame -> F.
        part_pose: float32 [E, 7] moving-part frame -> F.
        ref_points: float32 [K, S, 3] canonical clouds: base points in the object frame, part
            points in the part frame.
        ref_is_part: bool [K, S].
        ref_scores: float32 [K, S].
        k: neighbours (1, 2 or 3).
        eps: added to each distance [m] before inverting.
        out: optional float32 [E, N] to write into.
        check_ids: check ``object_ids`` against K (CPU only; reads two values on the host).

    Returns:
        float32 [E, N].
    """
    pts = U.float3(points, "points", (None, None))
    E, N = pts.shape[0], pts.shape[1]
    is_part = U.boolean(point_is_part, "point_is_part", (E, N))
    ids = U.int32(object_ids, "object_ids", (E,))
    bp = U.pose7(base_pose, "base_pose", (E,))
    pp = U.pose7(part_pose, "part_pose", (E,))
    ref = U.float3(ref_points, "ref_points", (None, None))
    K, S = ref.shape[0], ref.shape[1]
    ref_part = U.boolean(ref_is_part, "ref_is_part", (K, S))
    sc = U.as_torch(ref_scores, "ref_scores")
    U.check_shape(sc, "ref_scores", (K, S))
    sc = sc.to(torch.float32).contiguous()
    if not 1 <= int(k) <= 3:
        raise ValueError(f"transfer_scores: k must be 1, 2 or 3, got {k}")
    if E and K == 0:
        raise ValueError("transfer_scores: no canonical clouds (ref_points has 0 objects)")
    dev = U.same_device(pts, is_part, ids, bp, pp, ref, ref_part, sc)
    if check_ids and E and dev.type != "cuda":
        lo, hi = int(ids.min()), int(ids.max())
        if lo < 0 or hi >= K:
            raise ValueError(f"transfer_scores: object_ids must lie in [0, {K}) (ref_points has {K} objects), "
                             f"got values in [{lo}, {hi}]")
    if out is None:
        out = torch.empty((E, N), dtype=torch.float32, device=dev)
    else:
        U.check_shape(out, "out", (E, N))
        if out.dtype != torch.float32 or not out.is_contiguous() or out.device != dev:
            raise ValueError("transfer_scores: out must be a contiguous float32 tensor on the points' device")
    if E and N:
        U.launch(_transfer_scores_kernel, (E, N),
                 [U.to_wp(pts, wp.vec3), U.to_wp(is_part), U.to_wp(ids), U.to_wp(bp, wp.transform),
                  U.to_wp(pp, wp.transform), U.to_wp(ref, wp.vec3), U.to_wp(ref_part), U.to_wp(sc), int(k),
                  float(eps), U.to_wp(out)], dev)
    return out
