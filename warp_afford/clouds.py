"""Per-env partial point clouds fed to the policy: object points + finger points, with features.

Channels of ``points`` (float32 [E, N + 2F, 6]): ``x, y, z`` in the robot frame, moving-part mask,
affordance value (filled by the learning code), finger flag.

Modes:

- ``presampled`` (default, fast; the authors' approach): per object, ``num_surface`` surface
  points are sampled once (trimesh, seeded) on base and moving part, reduced to those visible
  from ``views`` (hidden-point removal at the closed pose), then ``num_points`` are chosen by
  farthest-point sampling. Every step a kernel moves the moving part's points with the part pose.
- ``raycast`` (true occlusion, for evaluation): per step depth from virtual cameras through
  ``warp_afford.kernels`` ray casting against per-part meshes; see ``warp_afford.raycast``. Its
  points change every step, so the learning code carries the CP's per-object map onto them
  (``kernels.transfer_scores``, part-aware 3-NN; the default) or, with ``raycast_scores='per_step'``,
  runs the CP on every env's cloud every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

CH_XYZ = slice(0, 3)
"""Channels of ``points`` holding x, y, z in the robot frame [m]."""
CH_MOVING = 3
"""Channel of ``points`` holding the moving-part mask (1 on the target part, 0 elsewhere)."""
CH_AFFORDANCE = 4
"""Channel of ``points`` holding the affordance score (written by the learning code, 0 by default)."""
CH_FINGER = 5
"""Channel of ``points`` holding the finger flag (1 on finger points)."""
NUM_CHANNELS = 6
"""Channels per point."""


@dataclass
class CloudCfg:
    mode: str = "presampled"
    """'presampled' or 'raycast'."""
    num_points: int = 2048
    """Object points per env (RLAfford: 2048 from 8192)."""
    num_surface: int = 8192
    """Surface samples per object before visibility reduction and FPS."""
    finger_points: int = 32
    """Points per finger."""
    views: tuple = ((-1.0, -0.6, 0.8), (-1.0, 0.0, 0.6), (-1.0, 0.6, 0.8))
    """Camera directions (object frame, pointing from the object towards the camera): the pre-sampled
    visibility's viewpoints and the ray-cast cameras."""
    view_distance: float = 2.5
    """Camera distance from the object centre [m] of the pre-sampled visibility and of ray-cast
    cameras with ``raycast_framing='fixed'``."""
    raycast_resolution: int = 64
    """Ray-cast mode: pixels per side of each camera."""
    raycast_fov_deg: float = 40.0
    """Ray-cast mode: field of view of each camera [deg]."""
    raycast_framing: str = "fit"
    """Ray-cast mode: 'fit' (per object and view, the least camera distance that keeps the object,
    posed anywhere in its joint range, inside the image) or 'fixed' (``view_distance``)."""
    raycast_margin: float = 1.05
    """Ray-cast mode, 'fit': the object stays inside the central 1 / margin of the image (>= 1)."""
    seed: int = 0


def hidden_point_removal(points: np.ndarray, camera: np.ndarray, radius_factor: float = 3.5) -> np.ndarray:
    """Indices of ``points`` [M, 3] visible from ``camera`` [3] (Katz et al. 2007, spherical flip)."""
    from scipy.spatial import ConvexHull

    p = points - camera
    norm = np.linalg.norm(p, axis=1, keepdims=True).clip(min=1e-9)
    R = norm.max() * (10.0**radius_factor)
    flipped = p + 2.0 * (R - norm) * (p / norm)
    hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    v = hull.vertices
    return np.sort(v[v < len(points)])


def _draw_seeds(rng: np.random.Generator) -> tuple[int, int]:
    """The two sampling seeds of one object (base, moving part), in the order they are drawn."""
    return int(rng.integers(2**31)), int(rng.integers(2**31))


def visible_surface_points(obj, cfg: CloudCfg, seeds: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface samples of one object visible from ``cfg.views`` at the closed pose (``seeds``: the
    base and moving-part sampling seeds, see ``_draw_seeds``).

    Returns:
        points float32 [M, 3] (object frame, part at its closed pose), is_part bool [M], and the
        part's closed pose T0 float64 [4, 4] (part frame -> object frame).
    """
    import trimesh

    base = obj.base.surface_mesh()
    part = obj.moving.surface_mesh()
    T0 = obj.part_pose_at(0.0)
    part_o = part.copy()
    part_o.apply_transform(T0)
    area = np.array([base.area, part.area])
    n_part = int(round(cfg.num_surface * area[1] / area.sum()))
    n_part = min(max(n_part, cfg.num_surface // 8), cfg.num_surface - 1)
    n_base = cfg.num_surface - n_part
    pb, _ = trimesh.sample.sample_surface(base, n_base, seed=seeds[0])
    pp_o, _ = trimesh.sample.sample_surface(part_o, n_part, seed=seeds[1])
    pts_o = np.vstack([pb, pp_o])
    is_part = np.r_[np.zeros(n_base, bool), np.ones(n_part, bool)]
    centre = pts_o.mean(0)
    visible = set()
    for d in cfg.views:
        d = np.asarray(d, dtype=np.float64)
        cam = centre + cfg.view_distance * d / np.linalg.norm(d)
        visible.update(hidden_point_removal(pts_o, cam).tolist())
    idx = np.array(sorted(visible), dtype=np.int64)
    if len(idx) < cfg.num_points:  # too few visible points: keep everything
        idx = np.arange(len(pts_o))
    return pts_o[idx].astype(np.float32), is_part[idx], T0


def sample_object_clouds(objects, cfg: CloudCfg, rng: np.random.Generator, device="cpu") -> tuple[np.ndarray, np.ndarray]:
    """Canonical clouds of several objects: visible surface points (per object, on the host), then
    ``cfg.num_points`` of each by farthest-point sampling in ONE batched launch on ``device``
    (ragged clouds through valid counts; the same indices as one call per object).

    Returns:
        points float32 [K, num_points, 3] (base points in the object frame, moving-part points in the
        part frame) and is_part bool [K, num_points].
    """
    from .kernels import farthest_point_sample

    seeds = [_draw_seeds(rng) for _ in objects]  # drawn in object order: results independent of threading
    if len(objects) >= 8:  # hidden-point removal (qhull) and sampling release the GIL in part: use threads
        import os
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=min(16, os.cpu_count() or 1)) as pool:
            vis = list(pool.map(lambda a: visible_surface_points(a[0], cfg, a[1]), zip(objects, seeds)))
    else:
        vis = [visible_surface_points(o, cfg, sd) for o, sd in zip(objects, seeds)]
    M = max(len(v[0]) for v in vis)
    padded = np.zeros((len(vis), M, 3), dtype=np.float32)
    for k, (p, _, _) in enumerate(vis):
        padded[k, : len(p)] = p
    counts = torch.tensor([len(v[0]) for v in vis], dtype=torch.int32, device=device)
    sel = farthest_point_sample(torch.as_tensor(padded, device=device), cfg.num_points, valid_counts=counts)
    sel = sel.cpu().numpy().astype(np.int64)
    pts_out, masks = [], []
    for k, (p, part_v, T0) in enumerate(vis):
        pts, part_mask = p[sel[k]].astype(np.float64), part_v[sel[k]]
        Tinv = np.linalg.inv(T0)  # moving-part points into the part frame
        pts[part_mask] = pts[part_mask] @ Tinv[:3, :3].T + Tinv[:3, 3]
        pts_out.append(pts.astype(np.float32))
        masks.append(part_mask)
    return np.stack(pts_out), np.stack(masks)


def sample_object_cloud(obj, cfg: CloudCfg, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Canonical cloud of one object (see :func:`sample_object_clouds`).

    Returns:
        points float32 [num_points, 3] (base points in the object frame, moving-part points in the
        part frame) and is_part bool [num_points].
    """
    pts, masks = sample_object_clouds([obj], cfg, rng)
    return pts[0], masks[0]


def finger_local_points(num: int) -> np.ndarray:
    """float32 [num, 3]: points on the left finger's pad box (finger frame); mirror y for the right."""
    # The rubber tip box of example-robot-data's panda finger: centre (0, 7.58e-3, 45.25e-3),
    # size 17.5e-3 x 15.2e-3 x 18.5e-3.
    g = np.random.default_rng(1234)
    c = np.array([0.0, 7.58e-3, 45.25e-3])
    h = np.array([17.5e-3, 15.2e-3, 18.5e-3]) / 2
    return (c + (g.random((num, 3)) * 2 - 1) * h).astype(np.float32)


class PointClouds:
    """Builds and updates every env's cloud on the env's device."""

    def __init__(self, env, cfg: CloudCfg | None = None):
        self.cfg = cfg or CloudCfg()
        if self.cfg.mode not in ("presampled", "raycast"):
            raise ValueError(f"Unknown point-cloud mode {self.cfg.mode!r}; use 'presampled' or 'raycast'")
        dev = env.device
        rng = np.random.default_rng(self.cfg.seed)
        pts, masks = sample_object_clouds(env.scene.objects, self.cfg, rng, device=dev)
        self.object_points = torch.as_tensor(pts, device=dev)
        """float32 [K, N, 3]: canonical object clouds (base points: object frame; part points: part frame)."""
        self.object_part_mask = torch.as_tensor(masks, device=dev)
        """bool [K, N]: True for moving-part points."""
        fl = finger_local_points(self.cfg.finger_points)
        fr = fl * np.array([1.0, -1.0, 1.0], dtype=np.float32)
        self.finger_local = torch.as_tensor(np.stack([fl, fr]), device=dev)
        """float32 [2, F, 3]: finger points in each finger's frame."""
        self.num_object_points = self.cfg.num_points
        self._part_index = self.object_part_mask.to(torch.int32)
        self.raycast = None
        if self.cfg.mode == "raycast":
            from .raycast import RaycastClouds

            self.raycast = RaycastClouds(env, self.cfg)

    def part_frame_points(self) -> torch.Tensor:
        """float32 [K, N, 3]: the canonical clouds (what the Contact Predictor sees)."""
        return self.object_points

    def compute(self, env) -> torch.Tensor:
        """float32 [E, N + 2F, 6] clouds of the current state (xyz in the robot frame).

        One kernel writes every channel of every point (xyz, part flag, affordance, finger flag):
        the [E, P, 6] tensor is the largest one of the step (0.8 GB at 16k envs), so it is written
        once instead of once per channel group."""
        from .kernels import policy_cloud

        common = dict(affordance=env.affordance, frame_pose_world=env.mount_pose_world)
        if self.raycast is not None:
            xyz, part_mask, _ = self.raycast.compute(env)  # xyz already in the robot frame
            return policy_cloud(self.finger_local, env.finger_pose_world, object_xyz=xyz,
                                object_part_flag=part_mask.float(), **common)
        return policy_cloud(
            self.finger_local, env.finger_pose_world, points=self.object_points, point_part=self._part_index,
            object_ids=env.object_id32, part_poses_world=env.object_poses_world, **common,
        )
