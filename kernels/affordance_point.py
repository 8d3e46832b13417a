"""Max-affordance point (MPO) and max-affordance point reward (MPR).

- :func:`max_affordance_point`: per env, the mean of the points whose score is within ``delta`` of
  that env's maximum score, divided by the number of points SELECTED (the public implementation
  divided by all N points, a known defect). The result is in the frame of ``points``: pass the
  points in the frame the policy sees, and compare it only with positions in that same frame.
- :func:`mpr_reward`: ``(1 / (1 + d^2))^2``, doubled when ``d <= near`` (inclusive), d = distance
  from the hand tip to the max-affordance point (same frame for both).
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U

__all__ = ["max_affordance_point", "mpr_reward"]


@wp.kernel
def _max_point_kernel(
    points: wp.array2d(dtype=wp.vec3),  # [E, N]
    scores: wp.array2d(dtype=wp.float32),  # [E, N]
    valid: wp.array2d(dtype=wp.bool),  # [E, N] or None
    delta: float,
    out_point: wp.array(dtype=wp.vec3),  # [E]
    out_count: wp.array(dtype=wp.int32),  # [E]
):
    # Block e (lanes stride over the N points of env e): block max of the valid scores, then
    # block sums of the selected points and of their number.
    e, lane = wp.tid()
    bd = wp.block_dim()
    n = points.shape[1]
    mx = float(-wp.inf)
    for i in range(lane, n, bd):
        ok = True
        if valid:
            ok = valid[e, i]
        if ok:
            mx = wp.max(mx, scores[e, i])
    m = wp.tile_max(wp.tile(mx))[0]
    thr = m - delta
    s = wp.vec3(0.0, 0.0, 0.0)
    c = int(0)
    for i in range(lane, n, bd):
        ok = True
        if valid:
            ok = valid[e, i]
        if ok and scores[e, i] >= thr:
            s += points[e, i]
            c += 1
    # (wp.tile of a vec3 would be a [block_dim, 3] scalar tile: reduce the components separately)
    total = wp.vec3(wp.tile_sum(wp.tile(s[0]))[0], wp.tile_sum(wp.tile(s[1]))[0], wp.tile_sum(wp.tile(s[2]))[0])
    cnt = wp.tile_sum(wp.tile(c))[0]
    if lane == 0:
        out_count[e] = cnt
        if cnt > 0:
            out_point[e] = total / float(cnt)
        else:
            out_point[e] = wp.vec3(0.0, 0.0, 0.0)


def max_affordance_point(points, scores, valid=None, delta: float = 0.1, return_count: bool = False):
    """Mean of the points whose score >= (max score - delta), per env.

    Args:
        points: float32 [E, N, 3] in the frame the caller wants the result in.
        scores: float32 [E, N] affordance scores.
        valid: optional bool [E, N]; invalid points neither set the maximum nor get selected.
        delta: selection band below the maximum (0.1 in the authors' code).
        return_count: also return int32 [E], the number of selected points.

    Returns:
        float32 [E, 3] (zeros for an env without valid points), same frame as ``points``.
    """
    points = U.float3(points, "points", (None, None))
    E, N = points.shape[0], points.shape[1]
    scores = U.as_torch(scores, "scores")
    U.check_shape(scores, "scores", (E, N))
    scores = scores.to(torch.float32).contiguous()
    if valid is not None:
        valid = U.boolean(valid, "valid", (E, N))
    dev = U.same_device(points, scores, valid)
    out = torch.zeros((E, 3), dtype=torch.float32, device=dev)
    cnt = torch.zeros((E,), dtype=torch.int32, device=dev)
    if E > 0 and N > 0:
        bd = U.tile_block_dim(dev)
        U.launch(
            _max_point_kernel,
            (E, bd),
            [
                U.to_wp(points, wp.vec3),
                U.to_wp(scores),
                None if valid is None else U.to_wp(valid),
                float(delta),
                U.to_wp(out, wp.vec3),
                U.to_wp(cnt),
            ],
            dev,
            block_dim=bd,
            cuda_block_dim=U.CUDA_BLOCK,
        )
    return (out, cnt) if return_count else out


@wp.kernel
def _mpr_kernel(
    hand_tip: wp.array(dtype=wp.vec3),  # [E]
    max_point: wp.array(dtype=wp.vec3),  # [E]
    near: float,
    out: wp.array(dtype=wp.float32),  # [E]
):
    # Thread e: reward of env e.
    e = wp.tid()
    d = wp.length(hand_tip[e] - max_point[e])
    r = 1.0 / (1.0 + d * d)
    r = r * r
    if d <= near:
        r = 2.0 * r
    out[e] = r


def mpr_reward(hand_tip, max_point, near: float = 0.1) -> torch.Tensor:
    """MPR per env: ``(1/(1+d^2))^2``, doubled when ``d <= near`` [m].

    Args:
        hand_tip: float32 [E, 3]; max_point: float32 [E, 3] (same frame).

    Returns:
        float32 [E].
    """
    hand_tip = U.float3(hand_tip, "hand_tip", (None,))
    E = hand_tip.shape[0]
    max_point = U.float3(max_point, "max_point", (E,))
    dev = U.same_device(hand_tip, max_point)
    out = torch.empty((E,), dtype=torch.float32, device=dev)
    if E > 0:
        inputs = [U.to_wp(hand_tip, wp.vec3), U.to_wp(max_point, wp.vec3), float(near), U.to_wp(out)]
        U.launch(_mpr_kernel, (E,), inputs, dev)
    return out
