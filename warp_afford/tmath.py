"""Small batched rigid-transform helpers in torch (quaternions are (x, y, z, w), as in Warp)."""

from __future__ import annotations

import torch


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v [..., 3] by unit quaternions q [..., 4] (x, y, z, w)."""
    qv = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * torch.cross(qv, v, dim=-1)
    return v + w * t + torch.cross(qv, t, dim=-1)


def quat_rotate_inv(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v [..., 3] by the inverse of unit quaternions q [..., 4]."""
    qv = -q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * torch.cross(qv, v, dim=-1)
    return v + w * t + torch.cross(qv, t, dim=-1)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of quaternions [..., 4] (x, y, z, w)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        dim=-1,
    )


def transform_point(pose: torch.Tensor, p_local: torch.Tensor) -> torch.Tensor:
    """p_world = pose * p_local, pose [..., 7] (px, py, pz, qx, qy, qz, qw), p_local [..., 3]."""
    return pose[..., :3] + quat_rotate(pose[..., 3:7], p_local)


def inverse_transform_point(pose: torch.Tensor, p_world: torch.Tensor) -> torch.Tensor:
    """p_local = pose^-1 * p_world."""
    return quat_rotate_inv(pose[..., 3:7], p_world - pose[..., :3])
