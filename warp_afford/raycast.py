"""Ray-cast partial point clouds (true occlusion, every step): the env's ``cloud__mode='raycast'``.

Per env, ``len(views)`` virtual pinhole cameras look at the object's centre from fixed directions
(object frame == world frame). By default (``raycast_framing='fit'``) each of an object's cameras
stands just far enough away that the object, posed anywhere in its joint range, stays inside the
central ``1 / raycast_margin`` of the image (see :func:`camera_placement`), so the object covers
most pixels whatever its size; ``'fixed'`` puts them at ``view_distance``, as the pre-sampled
visibility does. Each step: ``wp.mesh_query_ray`` against the object's base mesh
(object frame) and moving-part mesh (part frame, moved with the part pose) -> depth + part label
-> back-projection into the robot frame -> compaction -> ``num_points`` points by seeded stratified
uniform sampling (a fresh seed per step). Envs with fewer valid pixels are padded by resampling
(``mask`` False on repeats). Unlike the pre-sampled mode, occlusion changes as a door opens.
"""

from __future__ import annotations

import numpy as np
import torch


def camera_placement(obj, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(centre float64 [3] object frame, distance float64 [V] per view [m]) of one object's cameras.

    'fixed': the centre of the closed object's bounding box, ``cfg.view_distance`` for every view.
    'fit': the centre of the bounding box of the object over its joint range (the part posed at 9
    joint values from closed to fully open), and per view the least distance at which every vertex
    of those poses projects inside the central ``1 / cfg.raycast_margin`` of the image. A vertex p
    (relative to the centre; view direction u, image axes e1, e2 of ``look_at_pose``) lies at depth
    ``d - p.u`` and needs ``max(|p.e1|, |p.e2|) <= t (d - p.u)``, ``t = tan(fov / 2) / margin``;
    the camera also stays 10 cm in front of every vertex.
    """
    from .kernels import look_at_rotation

    base = obj.base.surface_mesh()
    part = obj.moving.surface_mesh()
    qs = [0.0] if cfg.raycast_framing == "fixed" else np.linspace(*obj.joint_limits, 9)
    verts = [np.asarray(base.vertices, dtype=np.float64)]
    pv = np.c_[np.asarray(part.vertices, dtype=np.float64), np.ones(len(part.vertices))]
    for q in qs:
        verts.append((pv @ obj.part_pose_at(float(q)).T)[:, :3])
    v = np.vstack(verts)
    centre = 0.5 * (v.min(0) + v.max(0))
    if cfg.raycast_framing == "fixed":
        return centre, np.full(len(cfg.views), float(cfg.view_distance))
    t = np.tan(np.radians(cfg.raycast_fov_deg) / 2) / cfg.raycast_margin
    p = v - centre
    dist = []
    for d in cfg.views:
        u = np.asarray(d, dtype=np.float64)
        u = u / np.linalg.norm(u)
        R = look_at_rotation(centre + u, centre)  # columns: camera x, y, z in the object frame
        lateral = np.abs(p @ R[:, :2]).max(1)  # the camera's x and y axes
        depth_along = p @ u
        # ... and at least 10 cm in front of the nearest vertex (a vertex on the view axis needs no depth)
        dist.append(float(max((depth_along + lateral / t).max(), depth_along.max() + 0.1)))
    return centre, np.asarray(dist)


class RaycastClouds:
    def __init__(self, env, cfg):
        from .kernels import PartMeshes, look_at_pose, pinhole_rays

        self.cfg = cfg
        dev = env.device
        if cfg.raycast_framing not in ("fit", "fixed"):
            raise ValueError(f"Unknown cloud__raycast_framing {cfg.raycast_framing!r}; use 'fit' or 'fixed'")
        if not cfg.raycast_margin >= 1.0:
            raise ValueError(f"cloud__raycast_margin={cfg.raycast_margin!r} must be >= 1 (1: the object's projection reaches the image border)")
        parts = []
        centres = []
        distances = []
        for obj in env.scene.objects:
            parts.append([obj.base.surface_mesh(), obj.moving.surface_mesh()])
            c, d = camera_placement(obj, cfg)
            centres.append(c)
            distances.append(d)
        self.meshes = PartMeshes(parts, device=dev)
        self.camera_distance = np.asarray(distances)
        """float64 [K, V]: each object's camera distances from its centre [m], per view."""
        W = H = int(cfg.raycast_resolution)
        f = 0.5 * W / np.tan(np.radians(cfg.raycast_fov_deg) / 2)
        self.rays = pinhole_rays(W, H, f, f, W / 2, H / 2, device=dev)
        cams = []
        for c, dist in zip(centres, distances):
            row = []
            for d, r in zip(cfg.views, dist):
                d = np.asarray(d, dtype=np.float64)
                row.append(look_at_pose(c + r * d / np.linalg.norm(d), c))
            cams.append(row)
        cams = torch.as_tensor(np.array(cams), dtype=torch.float32, device=dev)  # [K, V, 7]
        self.camera_poses_world = cams[env.object_id].contiguous()
        """float32 [E, V, 7]: camera -> world of every env's cameras."""
        self.capacity = len(cfg.views) * W * H
        self.step = torch.zeros((1,), dtype=torch.int32, device=dev)
        """int32 [1]: env steps so far, the sampling seed's offset (on device, advanced in place by
        :meth:`advance` in every env step: the step graph replays it). Observations taken between
        steps (reset, the runner's refresh after a CP update, a resumed run's first) reuse it, so
        they repeat the last step's sampling and a resumed run samples as the uninterrupted one."""

    valid_counts: torch.Tensor | None = None
    """int32 [E]: valid pixels (object hits) per env in the last :meth:`compute`; fewer than
    ``num_points`` means the cloud holds repeats."""

    def compute(self, env):
        """(points float32 [E, N, 3] robot frame, is_part bool [E, N], valid bool [E, N])."""
        from .kernels import raycast_point_cloud

        out = raycast_point_cloud(
            self.meshes, env.object_id32, env.object_poses_world, self.camera_poses_world, self.rays,
            capacity=self.capacity, num_points=self.cfg.num_points, method="uniform",
            seed=(self.cfg.seed * 1000003) & 0x3FFFFFFF, seed_offset=self.step, frame_pose_world=env.mount_pose_world,
        )
        self.valid_counts = out["counts"]
        return out["points"], out["labels"] == 2, out["mask"]

    def advance(self):
        """The next env step's sampling (called once per step, before its observation)."""
        self.step.add_(1).remainder_(1 << 30)
