"""Point clouds on the GPU: pre-sampled clouds moved with their parts, finger points, and
ray-cast (partial, occlusion-aware) clouds.

Conventions
-----------
- Poses are float32 ``[..., 7] = (px, py, pz, qx, qy, qz, qw)`` (the memory layout of
  ``wp.transform``; warp arrays of ``wp.transform`` are accepted too). A pose maps coordinates of
  its frame into the parent frame (usually world): ``x_world = pose * x_local``.
- ``frame_pose_world`` (optional, [E, 7]): express the outputs in that frame instead of the world
  (e.g. the robot base frame the policy sees); ``x_out = frame^-1 * x_world``.
- Part slots: part 0 = base, part 1 = moving part. Ray-cast labels: 0 none, 1 base, 2 moving part
  (``part + 1``).
- Rays: float32 ``[H, W, 2, 3]`` camera-space (origin, unit direction) per pixel, the layout of
  Newton's ``SensorCamera.compute_camera_rays_*`` (``(H, W, S, 2)`` of vec3; S must be 1, either
  layout is accepted). :func:`pinhole_rays` builds them; ``convention="opengl"`` (default, Newton's:
  camera looks along -Z, +Y up, +X right) or ``"opencv"`` (+Z forward, +Y down, +X right).
- Depth images are ray distances from the ray origin [m] (Newton's ``depth_image``), 0 = no hit.

Pipeline of a ray-cast cloud (all on device, no host sync):
``raycast_depth_labels`` (or Newton's SensorCamera + :func:`labels_from_shape_index`) ->
:func:`backproject` (points in a chosen frame, compacted per env in pixel order by a prefix sum:
deterministic on CPU and CUDA) -> :func:`sample_cloud` (fixed N by FPS or stratified uniform
sampling, padded by cyclic resampling and flagged in a mask).
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from . import _util as U
from .fps import farthest_point_sample, gather_points

__all__ = [
    "PartMeshes",
    "backproject",
    "finger_points",
    "labels_from_shape_index",
    "look_at_pose",
    "pinhole_rays",
    "policy_cloud",
    "raycast_depth_labels",
    "raycast_point_cloud",
    "sample_cloud",
    "transform_points",
    "transform_points_by_part",
]


@wp.func
def _to_frame(X: wp.transform, frame: wp.array(dtype=wp.transform), e: int) -> wp.transform:
    if frame:
        return wp.transform_inverse(frame[e]) * X
    return X


# ------------------------------------------------------------------------------------------------
# Pre-sampled clouds
# ------------------------------------------------------------------------------------------------


@wp.kernel
def _transform_points_kernel(
    points: wp.array2d(dtype=wp.vec3),  # [K, N] part frame
    object_ids: wp.array(dtype=wp.int32),  # [E]
    part_pose: wp.array(dtype=wp.transform),  # [E] part -> world
    frame: wp.array(dtype=wp.transform),  # [E] output frame -> world, or None
    out: wp.array2d(dtype=wp.vec3),  # [E, N]
):
    # Thread (e, n) moves point n of env e's object.
    e, n = wp.tid()
    X = _to_frame(part_pose[e], frame, e)
    out[e, n] = wp.transform_point(X, points[object_ids[e], n])


@wp.kernel
def _transform_points_by_part_kernel(
    points: wp.array2d(dtype=wp.vec3),  # [K, N], each in its own part's frame
    point_part: wp.array2d(dtype=wp.int32),  # [K, N] part slot of each point (0 base, 1 moving, ...)
    object_ids: wp.array(dtype=wp.int32),  # [E]
    part_poses: wp.array2d(dtype=wp.transform),  # [E, P] part -> world
    frame: wp.array(dtype=wp.transform),  # [E] or None
    out: wp.array2d(dtype=wp.vec3),  # [E, N]
):
    # Thread (e, n) moves point n of env e's object with the pose of the point's part.
    e, n = wp.tid()
    k = object_ids[e]
    p = wp.clamp(point_part[k, n], 0, part_poses.shape[1] - 1)
    X = _to_frame(part_poses[e, p], frame, e)
    out[e, n] = wp.transform_point(X, points[k, n])


def _frame_arg(frame_pose_world, E):
    if frame_pose_world is None:
        return None, None
    f = U.pose7(frame_pose_world, "frame_pose_world", (E,))
    return f, U.to_wp(f, wp.transform)


def _out_arg(out, shape, dev):
    if out is None:
        return torch.empty(shape, dtype=torch.float32, device=dev)
    out = U.as_torch(out, "out")
    U.check_shape(out, "out", shape)
    if out.dtype != torch.float32 or not out.is_contiguous() or out.device != dev:
        raise ValueError("out must be a contiguous float32 tensor on the inputs' device")
    return out


def transform_points(points_part, object_ids, part_pose_world, out=None, frame_pose_world=None) -> torch.Tensor:
    """Move each env's object's canonical points with its part pose.

    Args:
        points_part: float32 [K, N, 3], canonical points of each object in its part frame.
        object_ids: int32 [E], object of each env.
        part_pose_world: [E, 7] (or warp transform array [E]) part pose in the world.
        out: optional float32 [E, N, 3] to write into.
        frame_pose_world: optional [E, 7] output frame (default: world).

    Returns:
        float32 [E, N, 3].
    """
    pts = U.float3(points_part, "points_part", (None, None))
    N = pts.shape[1]
    ids = U.int32(object_ids, "object_ids", (None,))
    E = ids.shape[0]
    pose = U.pose7(part_pose_world, "part_pose_world", (E,))
    frame, frame_wp = _frame_arg(frame_pose_world, E)
    dev = U.same_device(pts, ids, pose, frame)
    out = _out_arg(out, (E, N, 3), dev)
    if E and N:
        U.launch(
            _transform_points_kernel,
            (E, N),
            [U.to_wp(pts, wp.vec3), U.to_wp(ids), U.to_wp(pose, wp.transform), frame_wp, U.to_wp(out, wp.vec3)],
            dev,
        )
    return out


def transform_points_by_part(
    points, point_part, object_ids, part_poses_world, out=None, frame_pose_world=None
) -> torch.Tensor:
    """One launch moving base and moving-part points, each with its own part's pose.

    Args:
        points: float32 [K, N, 3], each point in the frame of its part.
        point_part: int [K, N], part slot of each point (0 base, 1 moving part; clamped to [0, P)).
        object_ids: int32 [E].
        part_poses_world: [E, P, 7] pose of each part slot in the world.
        out, frame_pose_world: as in :func:`transform_points`.

    Returns:
        float32 [E, N, 3].
    """
    pts = U.float3(points, "points", (None, None))
    K, N = pts.shape[0], pts.shape[1]
    part = U.int32(point_part, "point_part", (K, N))
    ids = U.int32(object_ids, "object_ids", (None,))
    E = ids.shape[0]
    poses = U.pose7(part_poses_world, "part_poses_world", (E, None))
    frame, frame_wp = _frame_arg(frame_pose_world, E)
    dev = U.same_device(pts, part, ids, poses, frame)
    out = _out_arg(out, (E, N, 3), dev)
    if E and N:
        U.launch(
            _transform_points_by_part_kernel,
            (E, N),
            [
                U.to_wp(pts, wp.vec3),
                U.to_wp(part),
                U.to_wp(ids),
                U.to_wp(poses, wp.transform),
                frame_wp,
                U.to_wp(out, wp.vec3),
            ],
            dev,
        )
    return out


@wp.kernel
def _finger_points_kernel(
    finger_local: wp.array2d(dtype=wp.vec3),  # [2, F] points in each finger's body frame
    finger_pose: wp.array2d(dtype=wp.transform),  # [E, 2] finger body -> world
    frame: wp.array(dtype=wp.transform),  # [E] or None
    out: wp.array2d(dtype=wp.vec3),  # [E, 2F]
):
    # Thread (e, i) writes point i % F of finger i // F of env e.
    e, i = wp.tid()
    F = finger_local.shape[1]
    f = i // F
    X = _to_frame(finger_pose[e, f], frame, e)
    out[e, i] = wp.transform_point(X, finger_local[f, i - f * F])


def _finger_args(finger_local, finger_pose_world, frame_pose_world):
    """Checked (finger_local [2, F, 3], finger_pose_world [E, 2, 7], frame, frame as a warp arg)."""
    loc = U.as_torch(finger_local, "finger_local")
    if loc.dim() == 2:
        loc = loc.unsqueeze(0).expand(2, -1, -1)
    loc = U.float3(loc, "finger_local", (2, None))
    pose = U.pose7(finger_pose_world, "finger_pose_world", (None, 2))
    frame, frame_wp = _frame_arg(frame_pose_world, pose.shape[0])
    return loc, pose, frame, frame_wp


def finger_points(finger_local, finger_pose_world, frame_pose_world=None) -> torch.Tensor:
    """Finger points of both fingers of every env.

    Args:
        finger_local: float32 [F, 3] (same points for both fingers) or [2, F, 3], in each
            finger body's frame (32 per finger in the authors' setup).
        finger_pose_world: [E, 2, 7] pose of the left/right finger bodies.
        frame_pose_world: optional [E, 7] output frame.

    Returns:
        float32 [E, 2F, 3]: points 0..F-1 on finger 0, F..2F-1 on finger 1.
    """
    loc, pose, frame, frame_wp = _finger_args(finger_local, finger_pose_world, frame_pose_world)
    E, F = pose.shape[0], loc.shape[1]
    dev = U.same_device(loc, pose, frame)
    out = torch.empty((E, 2 * F, 3), dtype=torch.float32, device=dev)
    if E and F:
        U.launch(
            _finger_points_kernel,
            (E, 2 * F),
            [U.to_wp(loc, wp.vec3), U.to_wp(pose, wp.transform), frame_wp, U.to_wp(out, wp.vec3)],
            dev,
        )
    return out


POLICY_CLOUD_THREADS_PER_POINT = 1
"""Layout of :func:`policy_cloud`: 1 or 2 threads per point, or ``"tile"``. The values are the same
for every choice; only the speed differs. ``train/bench_kernels.py --only cloud`` times each on the
card. H200, 16368 envs x 2112 points (0.96 GB written and read): 1 thread 0.74 ms, 2: 0.96; the
kernel before the per-env transforms were composed once per env took 1.23 ms (two threads per
point). 3 and 6 threads per point were slower still on an H100 and an H200 and were dropped."""


@wp.kernel
def _cloud_frames_kernel(
    part_poses: wp.array2d(dtype=wp.transform),  # [E, P] part -> world, or None (given xyz)
    finger_pose: wp.array2d(dtype=wp.transform),  # [E, 2] finger body -> world
    frame: wp.array(dtype=wp.transform),  # [E] output frame -> world, or None
    out: wp.array2d(dtype=wp.transform),  # [E, P + 2]: part slots, then the two fingers -> output frame
):
    # Thread (e, j): transform j of env e (j < P a part slot, else finger j - P), composed once
    # per env instead of once per point.
    e, j = wp.tid()
    P = out.shape[1] - 2
    X = wp.transform_identity()
    if j < P:
        X = part_poses[e, j]
    else:
        X = finger_pose[e, j - P]
    out[e, j] = _to_frame(X, frame, e)


@wp.func
def _cloud_xyz(
    object_xyz: wp.array2d(dtype=wp.vec3), points: wp.array2d(dtype=wp.vec3), point_part: wp.array2d(dtype=wp.int32),
    object_ids: wp.array(dtype=wp.int32), finger_local: wp.array2d(dtype=wp.vec3),
    frames: wp.array2d(dtype=wp.transform), n_obj: int, e: int, i: int,
) -> wp.vec3:
    P = frames.shape[1] - 2
    if i < n_obj:
        if object_xyz:
            return object_xyz[e, i]
        k = object_ids[e]
        return wp.transform_point(frames[e, wp.clamp(point_part[k, i], 0, P - 1)], points[k, i])
    F = finger_local.shape[1]
    j = i - n_obj
    f = j // F
    return wp.transform_point(frames[e, P + f], finger_local[f, j - f * F])


@wp.func
def _cloud_flag(
    object_flag: wp.array2d(dtype=wp.float32), object_xyz: wp.array2d(dtype=wp.vec3),
    point_part: wp.array2d(dtype=wp.int32), object_ids: wp.array(dtype=wp.int32), n_obj: int, e: int, i: int,
) -> float:
    if i >= n_obj:
        return 0.0
    if object_xyz:
        return object_flag[e, i]
    if point_part[object_ids[e], i] != 0:
        return 1.0
    return 0.0


@wp.func
def _cloud_aff(affordance: wp.array2d(dtype=wp.float32), n_obj: int, e: int, i: int) -> float:
    if i < n_obj and affordance:
        return affordance[e, i]
    return 0.0


_cloud_vec6 = wp.types.vector(6, wp.float32)
POLICY_CLOUD_TILE = 128
"""Points per block of the tiled cloud kernel (``threads_per_point="tile"``) on CUDA."""


@wp.kernel(module="unique")  # its own module: a tile-codegen problem cannot break the other cloud kernels
def _policy_cloud_tiled_kernel(
    object_xyz: wp.array2d(dtype=wp.vec3),  # as _policy_cloud_kernel
    object_flag: wp.array2d(dtype=wp.float32),
    points: wp.array2d(dtype=wp.vec3),
    point_part: wp.array2d(dtype=wp.int32),
    object_ids: wp.array(dtype=wp.int32),
    frames: wp.array2d(dtype=wp.transform),
    finger_local: wp.array2d(dtype=wp.vec3),
    affordance: wp.array2d(dtype=wp.float32),
    n_obj: int,
    out: wp.array3d(dtype=wp.float32),  # [E, N + 2F, 6]
):
    # Block (e, b), thread `lane`: point i = b * block_dim + lane of env e, all 6 channels; the
    # block's [block_dim, 6] values go through a tile transpose so that the store of out[e, i0 :
    # i0 + block_dim, :] is one contiguous, coalesced write (rows past the env's last point are
    # left out by the tile store's bounds).
    e, b, lane = wp.tid()
    i = b * wp.block_dim() + lane
    v = _cloud_vec6()
    if i < out.shape[1]:
        xyz = _cloud_xyz(object_xyz, points, point_part, object_ids, finger_local, frames, n_obj, e, i)
        v = _cloud_vec6(xyz[0], xyz[1], xyz[2],
                        _cloud_flag(object_flag, object_xyz, point_part, object_ids, n_obj, e, i),
                        _cloud_aff(affordance, n_obj, e, i), wp.where(i < n_obj, 0.0, 1.0))
    t = wp.tile_transpose(wp.tile(v))  # [block_dim, 6]
    wp.tile_store(out[e], t, offset=(b * wp.block_dim(), 0))


@wp.kernel
def _policy_cloud_kernel(
    object_xyz: wp.array2d(dtype=wp.vec3),  # [E, N] object points already in the output frame, or None
    object_flag: wp.array2d(dtype=wp.float32),  # [E, N] moving-part flag with object_xyz, or None
    points: wp.array2d(dtype=wp.vec3),  # [K, N] canonical points, each in its part's frame (if object_xyz is None)
    point_part: wp.array2d(dtype=wp.int32),  # [K, N] part slot of each canonical point
    object_ids: wp.array(dtype=wp.int32),  # [E]
    frames: wp.array2d(dtype=wp.transform),  # [E, P + 2] part slots and fingers -> output frame
    finger_local: wp.array2d(dtype=wp.vec3),  # [2, F] points in each finger's body frame
    affordance: wp.array2d(dtype=wp.float32),  # [E, N] or None (zeros)
    n_obj: int,
    tpp: int,  # threads per point: 1 or 2 (the launch's last dimension)
    out: wp.array3d(dtype=wp.float32),  # [E, N + 2F, 6]
):
    # Thread (e, i, h), h < tpp (the launch's last dimension): part h of point i of env e's cloud,
    # channels 0-2 xyz; i < N an object point: 3 part flag, 4 affordance, 5 zero; else finger point
    # i - N: 3, 4 zero, 5 one. tpp 1: all six; 2: xyz | flag, aff, finger.
    e, i, h = wp.tid()
    if h == 0:
        xyz = _cloud_xyz(object_xyz, points, point_part, object_ids, finger_local, frames, n_obj, e, i)
        out[e, i, 0] = xyz[0]
        out[e, i, 1] = xyz[1]
        out[e, i, 2] = xyz[2]
    if tpp == 1 or h == 1:
        out[e, i, 3] = _cloud_flag(object_flag, object_xyz, point_part, object_ids, n_obj, e, i)
        out[e, i, 4] = _cloud_aff(affordance, n_obj, e, i)
        out[e, i, 5] = wp.where(i < n_obj, 0.0, 1.0)


def policy_cloud(
    finger_local, finger_pose_world, *, points=None, point_part=None, object_ids=None, part_poses_world=None,
    object_xyz=None, object_part_flag=None, affordance=None, frame_pose_world=None, out=None, threads_per_point=None,
) -> torch.Tensor:
    """The policy's point cloud of every env, all 6 channels written in one launch.

    Channels per point: ``xyz`` (output frame), moving-part flag, affordance, finger flag. Points
    ``0..N-1`` are the object's, ``N..N+2F-1`` the two fingers' (as :func:`finger_points`). The
    object points come either from canonical clouds moved with their parts (``points``,
    ``point_part``, ``object_ids``, ``part_poses_world``: as :func:`transform_points_by_part`; the
    part flag is ``point_part != 0``) or ready-made (``object_xyz`` float32 [E, N, 3] already in the
    output frame, with ``object_part_flag`` float32 [E, N], e.g. a ray-cast cloud).

    Args:
        finger_local: float32 [2, F, 3] (or [F, 3] for both fingers), finger body frames.
        finger_pose_world: [E, 2, 7] finger body poses.
        points, point_part, object_ids, part_poses_world: float32 [K, N, 3], int [K, N], int32 [E],
            [E, P, 7] (pre-sampled object clouds).
        object_xyz, object_part_flag: float32 [E, N, 3] and [E, N] (instead of the four above).
        affordance: optional float32 [E, N] (default zeros).
        frame_pose_world: optional [E, 7] output frame (default world; applied to canonical and
            finger points only: ``object_xyz`` is taken as given).
        out: optional contiguous float32 [E, N + 2F, 6] to write into.
        threads_per_point: 1 or 2 (default :data:`POLICY_CLOUD_THREADS_PER_POINT`), or
            ``"tile"`` (one thread per point, each block's points stored as one coalesced tile of
            :data:`POLICY_CLOUD_TILE` points): the same values, only the thread layout (speed) differs.

    Returns:
        float32 [E, N + 2F, 6].
    """
    tpp = POLICY_CLOUD_THREADS_PER_POINT if threads_per_point is None else threads_per_point
    if tpp not in (1, 2, "tile"):
        raise ValueError(f"threads_per_point must be 1, 2 or 'tile', got {tpp!r}")
    loc, fpose, frame, frame_wp = _finger_args(finger_local, finger_pose_world, frame_pose_world)
    E, F = fpose.shape[0], loc.shape[1]
    if object_xyz is not None:
        if points is not None or part_poses_world is not None:
            raise ValueError("pass either object_xyz (+ object_part_flag) or points/point_part/object_ids/part_poses_world")
        oxyz = U.float3(object_xyz, "object_xyz", (E, None))
        N = oxyz.shape[1]
        if object_part_flag is None:
            raise ValueError("object_xyz needs object_part_flag (float32 [E, N])")
        oflag = U.as_torch(object_part_flag, "object_part_flag")
        U.check_shape(oflag, "object_part_flag", (E, N))
        oflag = oflag.to(torch.float32).contiguous()
        pts = part = ids = poses = None  # null arrays: the kernel's given-xyz branch never reads them
        obj_args = [U.to_wp(oxyz, wp.vec3), U.to_wp(oflag)]
    else:
        if points is None or point_part is None or object_ids is None or part_poses_world is None:
            raise ValueError("policy_cloud needs points, point_part, object_ids and part_poses_world "
                             "(or object_xyz + object_part_flag)")
        pts = U.float3(points, "points", (None, None))
        K, N = pts.shape[0], pts.shape[1]
        part = U.int32(point_part, "point_part", (K, N))
        ids = U.int32(object_ids, "object_ids", (E,))
        poses = U.pose7(part_poses_world, "part_poses_world", (E, None))
        if poses.shape[1] == 0:
            raise ValueError("part_poses_world must hold at least one part pose per env, got shape "
                             f"{tuple(poses.shape)}")
        oxyz = oflag = None
        obj_args = [None, None]
    aff = None
    if affordance is not None:
        aff = U.as_torch(affordance, "affordance")
        U.check_shape(aff, "affordance", (E, N))
        if aff.dtype != torch.float32:
            raise ValueError(f"affordance must be float32, got {aff.dtype}")
        aff = aff.contiguous()
    dev = U.same_device(loc, fpose, frame, pts, part, ids, poses, oxyz, aff)
    out = _out_arg(out, (E, N + 2 * F, 6), dev)
    if E and N + 2 * F:
        P = 0 if poses is None else poses.shape[1]
        frames = torch.empty((E, P + 2, 7), dtype=torch.float32, device=dev)  # composed once per env
        U.launch(
            _cloud_frames_kernel,
            (E, P + 2),
            [None if poses is None else U.to_wp(poses, wp.transform), U.to_wp(fpose, wp.transform), frame_wp,
             U.to_wp(frames, wp.transform)],
            dev,
        )
        obj = [*obj_args, None if pts is None else U.to_wp(pts, wp.vec3), None if part is None else U.to_wp(part),
               None if ids is None else U.to_wp(ids), U.to_wp(frames, wp.transform), U.to_wp(loc, wp.vec3),
               None if aff is None else U.to_wp(aff), int(N)]
        if tpp == "tile":
            # Warp's CPU tiles have one thread unless wp.config.enable_cpu_blocks (Warp >= 1.20) is on
            B = POLICY_CLOUD_TILE if dev.type == "cuda" or getattr(wp.config, "enable_cpu_blocks", False) else 1
            U.launch_tiled(_policy_cloud_tiled_kernel, (E, -(-(N + 2 * F) // B)), [*obj, U.to_wp(out)], dev, B,
                           cuda_block_dim=POLICY_CLOUD_TILE)
        else:
            U.launch(_policy_cloud_kernel, (E, N + 2 * F, int(tpp)), [*obj, int(tpp), U.to_wp(out)], dev)
    return out


# ------------------------------------------------------------------------------------------------
# Cameras and rays
# ------------------------------------------------------------------------------------------------


def pinhole_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float, convention: str = "opengl",
                 device="cpu") -> torch.Tensor:
    """Camera-space pinhole rays through pixel centres, float32 [H, W, 2, 3] (origin 0, unit dir).

    Pixel (row y, column x) has image coordinates (x + 0.5, y + 0.5); ``cx, cy`` in the same units.
    ``convention``: ``"opengl"`` (-Z forward, +Y up; Newton's SensorCamera) or ``"opencv"``
    (+Z forward, +Y down). (Built once per camera model on the host, then copied to ``device``.)
    """
    if convention not in ("opengl", "opencv"):
        raise ValueError(f"convention must be 'opengl' or 'opencv', got {convention!r}")
    xs = (np.arange(width, dtype=np.float64) + 0.5 - cx) / fx
    ys = (np.arange(height, dtype=np.float64) + 0.5 - cy) / fy
    X, Y = np.meshgrid(xs, ys)  # [H, W]
    if convention == "opencv":
        d = np.stack([X, Y, np.ones_like(X)], -1)
    else:
        d = np.stack([X, -Y, -np.ones_like(X)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    rays = np.zeros((height, width, 2, 3), dtype=np.float32)
    rays[:, :, 1] = d
    return torch.from_numpy(rays).to(device)


def look_at_rotation(eye, target, up=(0.0, 0.0, 1.0), convention: str = "opengl") -> np.ndarray:
    """float64 [3, 3]: the rotation (camera -> world; columns: camera x, y, z) of a camera at ``eye``
    looking at ``target`` (host-side helper)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:
        r = np.cross(f, np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    if convention == "opengl":
        return np.stack([r, u, -f], axis=1)
    if convention == "opencv":
        return np.stack([r, -u, f], axis=1)
    raise ValueError(f"convention must be 'opengl' or 'opencv', got {convention!r}")


def look_at_pose(eye, target, up=(0.0, 0.0, 1.0), convention: str = "opengl") -> np.ndarray:
    """Camera pose [7] (camera -> world) at ``eye`` looking at ``target`` (host-side helper)."""
    R = look_at_rotation(eye, target, up, convention)
    return np.concatenate([np.asarray(eye, dtype=np.float64), _matrix_to_quat_xyzw(R)]).astype(np.float32)


def _matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    t = np.trace(R)
    if t > 0.0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _rays_arg(rays, dev) -> torch.Tensor:
    if isinstance(rays, wp.array):  # Newton: (H, W, S, 2) of vec3
        rays = wp.to_torch(rays)
    r = U.as_torch(rays, "rays")
    if r.dim() == 5:
        if r.shape[2] != 1:
            raise ValueError("rays with several samples per pixel are not supported (S must be 1)")
        r = r[:, :, 0]
    U.check_shape(r, "rays", (None, None, 2, 3))
    r = r.to(torch.float32).contiguous()
    if r.device != dev:
        raise ValueError(f"rays are on {r.device}, other inputs on {dev}")
    return r


# ------------------------------------------------------------------------------------------------
# Ray casting against per-object part meshes
# ------------------------------------------------------------------------------------------------


class PartMeshes:
    """One ``wp.Mesh`` per (object, part slot), each in its part frame.

    Args:
        parts: per object, a list of P part meshes (slot 0 base, 1 moving part); each a
            ``trimesh.Trimesh``, a ``(vertices [V,3], faces [T,3])`` pair, or None (no geometry).
        device: torch device (or string).

    Attributes:
        ids: warp uint64 array [K, P] of mesh ids (0 = no mesh).
    """

    def __init__(self, parts, device="cpu"):
        self.device = torch.device(device)
        wdev = U.wp_device(self.device)
        K = len(parts)
        P = max((len(p) for p in parts), default=0)
        if K == 0 or P == 0:
            raise ValueError("PartMeshes needs at least one object with one part")
        self.meshes = []
        ids = np.zeros((K, P), dtype=np.uint64)
        for k, obj in enumerate(parts):
            for p, m in enumerate(obj):
                if m is None:
                    continue
                if hasattr(m, "vertices") and hasattr(m, "faces"):
                    v, f = np.asarray(m.vertices), np.asarray(m.faces)
                else:
                    v, f = (np.asarray(a) for a in m)
                mesh = wp.Mesh(
                    points=wp.array(v.astype(np.float32), dtype=wp.vec3, device=wdev),
                    indices=wp.array(f.astype(np.int32).reshape(-1), dtype=wp.int32, device=wdev),
                )
                self.meshes.append(mesh)
                ids[k, p] = mesh.id
        self.num_objects, self.num_parts = K, P
        self.ids = wp.array(ids, dtype=wp.uint64, device=wdev)


@wp.kernel
def _raycast_kernel(
    mesh_ids: wp.array2d(dtype=wp.uint64),  # [K, P]
    object_ids: wp.array(dtype=wp.int32),  # [E]
    part_poses: wp.array2d(dtype=wp.transform),  # [E, P] part -> world
    cam_poses: wp.array2d(dtype=wp.transform),  # [E, V] camera -> world
    rays: wp.array3d(dtype=wp.vec3),  # [H, W, 2] camera-space origin, direction
    max_dist: float,
    depth: wp.array4d(dtype=wp.float32),  # [E, V, H, W] ray distance, 0 = miss
    labels: wp.array4d(dtype=wp.int32),  # [E, V, H, W] 0 none, part + 1
):
    # Thread (e, v, y, x) casts pixel (y, x) of camera v of env e against every part mesh of env
    # e's object (ray moved into each part's frame) and keeps the nearest hit.
    e, v, y, x = wp.tid()
    C = cam_poses[e, v]
    o = wp.transform_point(C, rays[y, x, 0])
    d = wp.transform_vector(C, rays[y, x, 1])
    k = object_ids[e]
    best = max_dist
    lab = int(0)
    for p in range(mesh_ids.shape[1]):
        mid = mesh_ids[k, p]
        if mid != wp.uint64(0):
            Xi = wp.transform_inverse(part_poses[e, p])
            q = wp.mesh_query_ray(mid, wp.transform_point(Xi, o), wp.transform_vector(Xi, d), best)
            if q.result and q.t < best:
                best = q.t
                lab = p + 1
    if lab > 0:
        depth[e, v, y, x] = best
    else:
        depth[e, v, y, x] = 0.0
    labels[e, v, y, x] = lab


def raycast_depth_labels(meshes: PartMeshes, object_ids, part_poses_world, camera_poses_world, rays,
                         max_dist: float = 10.0):
    """Depth and part labels of every env's cameras by ``wp.mesh_query_ray`` on its object's parts.

    Args:
        meshes: :class:`PartMeshes` (K objects, P part slots).
        object_ids: int32 [E].
        part_poses_world: [E, P, 7] world pose of each part slot.
        camera_poses_world: [E, V, 7] camera -> world (camera axes as in ``rays``).
        rays: [H, W, 2, 3] camera-space rays (see module doc).
        max_dist: hits beyond this ray distance are ignored [m].

    Returns:
        (depth float32 [E, V, H, W] ray distance (0 = miss), labels int32 [E, V, H, W]
        (0 none, 1 base, 2 moving part, i.e. slot + 1)).
    """
    ids = U.int32(object_ids, "object_ids", (None,))
    E = ids.shape[0]
    P = meshes.num_parts
    parts = U.pose7(part_poses_world, "part_poses_world", (E, P))
    cams = U.pose7(camera_poses_world, "camera_poses_world", (E, None))
    V = cams.shape[1]
    dev = U.same_device(ids, parts, cams)
    if dev != meshes.device:
        raise ValueError(f"meshes are on {meshes.device}, inputs on {dev}")
    r = _rays_arg(rays, dev)
    H, W = r.shape[0], r.shape[1]
    depth = torch.empty((E, V, H, W), dtype=torch.float32, device=dev)
    labels = torch.empty((E, V, H, W), dtype=torch.int32, device=dev)
    if E and V and H and W:
        U.launch(
            _raycast_kernel,
            (E, V, H, W),
            [
                meshes.ids,
                U.to_wp(ids),
                U.to_wp(parts, wp.transform),
                U.to_wp(cams, wp.transform),
                U.to_wp(r.reshape(H, W, 2, 3), wp.vec3),
                float(max_dist),
                U.to_wp(depth),
                U.to_wp(labels),
            ],
            dev,
        )
    return depth, labels


@wp.kernel
def _shape_label_kernel(
    shape_index: wp.array(dtype=wp.int32),  # [n] Newton shape ids (uint32 bits; 0xFFFFFFFF miss -> -1)
    shape_label: wp.array(dtype=wp.int32),  # [num_shapes]
    out: wp.array(dtype=wp.int32),  # [n]
):
    # Thread i maps pixel i's shape id to a label (ids outside the table, e.g. misses, -> 0).
    i = wp.tid()
    s = shape_index[i]
    lab = int(0)
    if s >= 0 and s < shape_label.shape[0]:
        lab = shape_label[s]
    out[i] = lab


def labels_from_shape_index(shape_index, shape_label) -> torch.Tensor:
    """Labels from a Newton ``SensorCamera`` shape-index image.

    Args:
        shape_index: uint32 / int32 image of global shape ids (any shape, e.g. [E*V, H, W] as
            Newton allocates it; a warp array is accepted), 0xFFFFFFFF = no hit.
        shape_label: int32 [num_shapes], label per shape (0 ignore, 1 base, 2 moving part).

    Returns:
        int32 labels with the shape of ``shape_index`` (reshape to [E, V, H, W] for :func:`backproject`).
    """
    si = U.as_torch(shape_index, "shape_index")
    if si.dtype == torch.uint32:
        si = si.view(torch.int32)
    elif si.dtype != torch.int32:
        si = si.to(torch.int32)
    si = si.contiguous()
    lut = U.int32(shape_label, "shape_label", (None,))
    dev = U.same_device(si, lut)
    out = torch.empty(si.shape, dtype=torch.int32, device=dev)
    if si.numel():
        inputs = [U.to_wp(si.reshape(-1)), U.to_wp(lut), U.to_wp(out.reshape(-1))]
        U.launch(_shape_label_kernel, (si.numel(),), inputs, dev)
    return out


# ------------------------------------------------------------------------------------------------
# Back-projection with compaction
# ------------------------------------------------------------------------------------------------


@wp.kernel
def _valid_pixel_kernel(
    depth: wp.array(dtype=wp.float32),  # [E*V*H*W]
    labels: wp.array(dtype=wp.int32),  # [E*V*H*W]
    flags: wp.array(dtype=wp.int32),  # [E*V*H*W]
):
    # Thread i flags pixel i valid when it has a label > 0 and a depth > 0.
    i = wp.tid()
    f = int(0)
    if labels[i] > 0 and depth[i] > 0.0:
        f = 1
    flags[i] = f


@wp.kernel
def _backproject_kernel(
    depth: wp.array4d(dtype=wp.float32),  # [E, V, H, W]
    labels: wp.array4d(dtype=wp.int32),  # [E, V, H, W]
    flags: wp.array(dtype=wp.int32),  # [E*V*H*W]
    scan: wp.array(dtype=wp.int32),  # [E*V*H*W] exclusive prefix sum of flags
    rays: wp.array3d(dtype=wp.vec3),  # [H, W, 2]
    cam_poses: wp.array2d(dtype=wp.transform),  # [E, V] camera -> world
    frame: wp.array(dtype=wp.transform),  # [E] output frame -> world, or None
    out_points: wp.array2d(dtype=wp.vec3),  # [E, cap]
    out_labels: wp.array2d(dtype=wp.int32),  # [E, cap]
    out_counts: wp.array(dtype=wp.int32),  # [E] valid pixels (may exceed cap)
):
    # Thread (e, v, y, x) writes its valid pixel's 3-D point to slot scan[i] - scan[env start] of
    # env e (pixel order); the env's last pixel writes the env's count.
    e, v, y, x = wp.tid()
    V = depth.shape[1]
    H = depth.shape[2]
    W = depth.shape[3]
    per_env = V * H * W
    i = ((e * V + v) * H + y) * W + x
    first = e * per_env
    if flags[i] != 0:
        slot = scan[i] - scan[first]
        if slot < out_points.shape[1]:
            X = _to_frame(cam_poses[e, v], frame, e)
            pc = rays[y, x, 0] + depth[e, v, y, x] * rays[y, x, 1]
            out_points[e, slot] = wp.transform_point(X, pc)
            out_labels[e, slot] = labels[e, v, y, x]
    if i == first + per_env - 1:
        out_counts[e] = scan[i] + flags[i] - scan[first]


def backproject(depth, labels, rays, camera_poses_world, capacity: int, frame_pose_world=None):
    """Back-project labelled depth pixels to 3-D points, compacted per env.

    Args:
        depth: float32 [E, V, H, W] ray distances (0 = none), e.g. from :func:`raycast_depth_labels`
            or Newton's ``SensorCamera.update(depth_image=...)`` reshaped to [E, V, H, W].
        labels: int [E, V, H, W]; pixels with label <= 0 are dropped.
        rays: [H, W, 2, 3] camera-space rays used for the depth.
        camera_poses_world: [E, V, 7] camera -> world.
        capacity: C, points kept per env (the first C valid pixels in (view, row, column) order).
        frame_pose_world: optional [E, 7] output frame (default world).

    Returns:
        (points float32 [E, C, 3] (rows beyond min(count, C) undefined), labels int32 [E, C],
        counts int32 [E] = number of valid pixels, which may exceed C).
    """
    depth = U.as_torch(depth, "depth")
    U.check_shape(depth, "depth", (None, None, None, None))
    E, V, H, W = depth.shape
    depth = depth.to(torch.float32).contiguous()
    labels = U.int32(labels, "labels", (E, V, H, W))
    cams = U.pose7(camera_poses_world, "camera_poses_world", (E, V))
    frame, frame_wp = _frame_arg(frame_pose_world, E)
    dev = U.same_device(depth, labels, cams, frame)
    r = _rays_arg(rays, dev)
    U.check_shape(r, "rays", (H, W, 2, 3))
    C = int(capacity)
    out_pts = torch.zeros((E, C, 3), dtype=torch.float32, device=dev)
    out_lab = torch.zeros((E, C), dtype=torch.int32, device=dev)
    counts = torch.zeros((E,), dtype=torch.int32, device=dev)
    n = E * V * H * W
    if n == 0:
        return out_pts, out_lab, counts
    flags = torch.empty((n,), dtype=torch.int32, device=dev)
    scan = torch.empty((n,), dtype=torch.int32, device=dev)
    U.launch(_valid_pixel_kernel, (n,), [U.to_wp(depth.reshape(n)), U.to_wp(labels.reshape(n)), U.to_wp(flags)], dev)
    if dev.type == "cuda":
        with wp.ScopedStream(U.wp_stream(dev)):
            wp.utils.array_scan(U.to_wp_array(flags), U.to_wp_array(scan), inclusive=False)
    else:
        wp.utils.array_scan(U.to_wp_array(flags), U.to_wp_array(scan), inclusive=False)
    U.launch(
        _backproject_kernel,
        (E, V, H, W),
        [
            U.to_wp(depth),
            U.to_wp(labels),
            U.to_wp(flags),
            U.to_wp(scan),
            U.to_wp(r, wp.vec3),
            U.to_wp(cams, wp.transform),
            frame_wp,
            U.to_wp(out_pts, wp.vec3),
            U.to_wp(out_lab),
            U.to_wp(counts),
        ],
        dev,
    )
    return out_pts, out_lab, counts


# ------------------------------------------------------------------------------------------------
# Sampling to a fixed size
# ------------------------------------------------------------------------------------------------


@wp.kernel
def _stratified_kernel(
    counts: wp.array(dtype=wp.int32),  # [E] valid points per env
    capacity: int,
    num_points: int,
    seed: int,
    seed_offset: wp.array(dtype=wp.int32),  # [1] or None: added to seed (a device counter: graph-safe)
    out_idx: wp.array2d(dtype=wp.int32),  # [E, N]
    out_mask: wp.array2d(dtype=wp.bool),  # [E, N]
):
    # Thread (e, j) picks sample j of env e: with m >= N valid points, a uniformly random index in
    # stratum [floor(j*m/N), floor((j+1)*m/N)) (distinct, pixel-order strata); with m < N, index
    # j % m (cyclic padding, mask False for j >= m); with m == 0, index 0 and mask False.
    e, j = wp.tid()
    m = wp.min(counts[e], capacity)
    idx = int(0)
    ok = False
    if m >= num_points:
        a = int(wp.int64(j) * wp.int64(m) // wp.int64(num_points))
        b = int(wp.int64(j + 1) * wp.int64(m) // wp.int64(num_points))
        s = seed
        if seed_offset:
            s = seed + seed_offset[0]
        state = wp.rand_init(s, e * num_points + j)
        idx = a + wp.randi(state, 0, b - a)
        ok = True
    elif m > 0:
        idx = j % m
        ok = j < m
    out_idx[e, j] = idx
    out_mask[e, j] = ok


def sample_cloud(points, counts, num_points: int = 2048, method: str = "uniform", seed: int = 0, labels=None,
                 fps_start: int = 0, seed_offset=None):
    """Sample a fixed number of points per env from compacted clouds.

    Args:
        points: float32 [E, C, 3]; the first ``min(counts[e], C)`` rows of env e are valid.
        counts: int32 [E].
        num_points: N.
        method: ``"uniform"``: stratified uniform selection in storage (pixel) order, seeded by
            ``seed`` (change it per call for fresh samples), distinct indices when the env has at
            least N points; ``"fps"``: farthest point sampling from index ``fps_start``.
        seed_offset: optional int32 [1] device tensor added to ``seed`` inside the kernel (a step
            counter that a captured CUDA graph advances itself).
        labels: optional int [E, C] gathered alongside.

    Envs with fewer than N valid points are padded by cyclic resampling of their points (mask
    False on the repeats); an env with no point gets zeros and an all-False mask.

    Returns:
        dict with ``points`` float32 [E, N, 3], ``mask`` bool [E, N] (True = first use of a valid
        point), ``indices`` int32 [E, N] into dim 1 of ``points``, and ``labels`` int32 [E, N]
        (only if labels were given; 0 where the env had no point).
    """
    pts = U.float3(points, "points", (None, None))
    E, C = pts.shape[0], pts.shape[1]
    cnt = U.int32(counts, "counts", (E,))
    dev = U.same_device(pts, cnt)
    N = int(num_points)
    if method == "fps":
        valid = torch.clamp(cnt, max=C)
        idx, mask = farthest_point_sample(pts, N, start=fps_start, valid_counts=valid, return_mask=True)
    elif method == "uniform":
        idx = torch.empty((E, N), dtype=torch.int32, device=dev)
        mask = torch.empty((E, N), dtype=torch.bool, device=dev)
        if E and N:
            off = None
            if seed_offset is not None:
                off = U.to_wp(U.int32(seed_offset, "seed_offset", (1,)))
            inputs = [U.to_wp(cnt), C, N, int(seed) & 0x7FFFFFFF, off, U.to_wp(idx), U.to_wp(mask)]
            U.launch(_stratified_kernel, (E, N), inputs, dev)
    else:
        raise ValueError(f"method must be 'uniform' or 'fps', got {method!r}")
    any_point = (cnt > 0).unsqueeze(1)
    out = {"indices": idx, "mask": mask}
    if C == 0:
        out["points"] = torch.zeros((E, N, 3), dtype=torch.float32, device=dev)
        if labels is not None:
            out["labels"] = torch.zeros((E, N), dtype=torch.int32, device=dev)
        return out
    out["points"] = gather_points(pts, idx) * any_point.unsqueeze(2)
    if labels is not None:
        lab = U.int32(labels, "labels", (E, C))
        out["labels"] = gather_points(lab, idx) * any_point
    return out


def raycast_point_cloud(meshes: PartMeshes, object_ids, part_poses_world, camera_poses_world, rays,
                        capacity: int, num_points: int = 2048, method: str = "uniform", seed: int = 0,
                        frame_pose_world=None, max_dist: float = 10.0, seed_offset=None):
    """:func:`raycast_depth_labels` -> :func:`backproject` -> :func:`sample_cloud` in one call.

    Returns the :func:`sample_cloud` dict (``points`` [E, N, 3] in ``frame_pose_world`` or world,
    ``labels`` [E, N] (1 base, 2 moving part), ``mask``, ``indices``) plus ``counts`` [E] (valid
    pixels per env).
    """
    depth, lab = raycast_depth_labels(meshes, object_ids, part_poses_world, camera_poses_world, rays, max_dist)
    pts, plab, counts = backproject(depth, lab, rays, camera_poses_world, capacity, frame_pose_world)
    out = sample_cloud(pts, counts, num_points, method=method, seed=seed, labels=plab, seed_offset=seed_offset)
    out["counts"] = counts
    return out
