"""Ray-cast partial point clouds (true occlusion, every step): the env's ``cloud__mode='raycast'``.

Per env, ``len(views)`` virtual pinhole cameras look at the object's centre from fixed directions
(object frame == world frame). Each step: ``wp.mesh_query_ray`` against the object's base mesh
(object frame) and moving-part mesh (part frame, moved with the part pose) -> depth + part label
-> back-projection into the robot frame -> compaction -> ``num_points`` points by seeded stratified
uniform sampling (a fresh seed per step). Envs with fewer valid pixels are padded by resampling
(``mask`` False on repeats). Unlike the pre-sampled mode, occlusion changes as a door opens.
"""

from __future__ import annotations

import numpy as np
import torch


class RaycastClouds:
    def __init__(self, env, cfg):
        from .kernels import PartMeshes, look_at_pose, pinhole_rays

        self.cfg = cfg
        dev = env.device
        parts = []
        centres = []
        for obj in env.scene.objects:
            base = obj.base.surface_mesh()
            part = obj.moving.surface_mesh()
            parts.append([base, part])
            part_o = part.copy()
            part_o.apply_transform(obj.part_pose_at(0.0))
            centres.append(np.vstack([base.bounds, part_o.bounds]).mean(0))
        self.meshes = PartMeshes(parts, device=dev)
        W = H = int(cfg.raycast_resolution)
        f = 0.5 * W / np.tan(np.radians(cfg.raycast_fov_deg) / 2)
        self.rays = pinhole_rays(W, H, f, f, W / 2, H / 2, device=dev)
        cams = []
        for c in centres:
            row = []
            for d in cfg.views:
                d = np.asarray(d, dtype=np.float64)
                row.append(look_at_pose(c + cfg.view_distance * d / np.linalg.norm(d), c))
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

    def compute(self, env):
        """(points float32 [E, N, 3] robot frame, is_part bool [E, N], valid bool [E, N])."""
        from .kernels import raycast_point_cloud

        out = raycast_point_cloud(
            self.meshes, env.object_id32, env.object_poses_world, self.camera_poses_world, self.rays,
            capacity=self.capacity, num_points=self.cfg.num_points, method="uniform",
            seed=(self.cfg.seed * 1000003) & 0x3FFFFFFF, seed_offset=self.step, frame_pose_world=env.mount_pose_world,
        )
        return out["points"], out["labels"] == 2, out["mask"]

    def advance(self):
        """The next env step's sampling (called once per step, before its observation)."""
        self.step.add_(1).remainder_(1 << 30)
