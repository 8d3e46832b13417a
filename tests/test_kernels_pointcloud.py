"""Point-cloud kernels (pre-sampled transforms, finger points, ray casting, back-projection,
sampling) against NumPy twins, CPU Warp."""

import numpy as np
import pytest
import torch
import trimesh
import warp as wp

from warp_afford.assets.spec import quat_to_matrix  # float64 NumPy pose algebra
from warp_afford.kernels import (
    PartMeshes,
    backproject,
    farthest_point_sample,
    finger_points,
    labels_from_shape_index,
    look_at_pose,
    pinhole_rays,
    policy_cloud,
    raycast_depth_labels,
    raycast_point_cloud,
    sample_cloud,
    transform_points,
    transform_points_by_part,
)

# ---------------------------------------------------------------- NumPy twins of the pose algebra




def apply_pose(pose, pts):
    return pts @ quat_to_matrix(pose[3:]).T + pose[:3]


def apply_inverse(pose, pts):
    return (pts - pose[:3]) @ quat_to_matrix(pose[3:])


def random_poses(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.uniform(-1, 1, (n, 3)), q], 1).astype(np.float32)


def yaw_pose(pos, angle):
    return np.array([*pos, 0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)], np.float32)


def T(x):
    return torch.from_numpy(np.ascontiguousarray(x))


# ---------------------------------------------------------------- pre-sampled clouds


def test_transform_points_random_with_frame():
    rng = np.random.default_rng(0)
    K, N, E = 3, 50, 5
    pts = rng.normal(size=(K, N, 3)).astype(np.float32)
    ids = np.array([2, 0, 1, 2, 0], np.int32)
    pose, frame = random_poses(rng, E), random_poses(rng, E)
    got = transform_points(T(pts), T(ids), T(pose)).numpy()
    got_f = transform_points(T(pts), T(ids), T(pose), frame_pose_world=T(frame)).numpy()
    for e in range(E):
        w = apply_pose(pose[e].astype(np.float64), pts[ids[e]])
        np.testing.assert_allclose(got[e], w, atol=1e-5)
        np.testing.assert_allclose(got_f[e], apply_inverse(frame[e].astype(np.float64), w), atol=1e-5)
    out = torch.zeros(E, N, 3)
    assert transform_points(T(pts), T(ids), T(pose), out=out) is out


def test_opened_door_points_move_with_the_door():
    # object 0: base points (frame) part 0 + door leaf points part 1, door hinged on z at (0, -0.3)
    rng = np.random.default_rng(1)
    base = rng.uniform([-0.2, -0.4, 0.0], [0.2, 0.4, 0.8], (40, 3))
    door = rng.uniform([-0.02, 0.0, 0.1], [0.02, 0.6, 0.7], (24, 3))  # door frame: hinge at origin
    pts = np.concatenate([base, door])[None].astype(np.float32)
    part = np.array([[0] * 40 + [1] * 24], np.int32)
    base_pose = np.array([1.0, 0.0, 0.0, 0, 0, 0, 1], np.float32)
    hinge = np.array([0.8, -0.3, 0.0])
    angles = [0.0, 0.7]
    poses = np.stack([np.stack([base_pose, yaw_pose(hinge, a)]) for a in angles])  # [E=2, P=2, 7]
    got = transform_points_by_part(T(pts), T(part), T(np.zeros(2, np.int32)), T(poses)).numpy()
    for e, a in enumerate(angles):
        np.testing.assert_allclose(got[e, :40], base + [1.0, 0, 0], atol=1e-5)  # base did not move
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        np.testing.assert_allclose(got[e, 40:], door @ R.T + hinge, atol=1e-5)
    # the opened door's points moved, rigidly (distances to the hinge axis kept)
    assert np.abs(got[1, 40:] - got[0, 40:]).max() > 0.1
    r0 = np.linalg.norm((got[0, 40:] - hinge)[:, :2], axis=1)
    r1 = np.linalg.norm((got[1, 40:] - hinge)[:, :2], axis=1)
    np.testing.assert_allclose(r0, r1, atol=1e-5)


def test_finger_points():
    rng = np.random.default_rng(2)
    E, F = 3, 32
    loc = rng.normal(size=(F, 3)).astype(np.float32) * 0.01
    poses = random_poses(rng, 2 * E).reshape(E, 2, 7)
    frame = random_poses(rng, E)
    got = finger_points(T(loc), T(poses), frame_pose_world=T(frame)).numpy()
    assert got.shape == (E, 2 * F, 3)
    for e in range(E):
        for f in range(2):
            w = apply_pose(poses[e, f].astype(np.float64), loc)
            np.testing.assert_allclose(got[e, f * F:(f + 1) * F], apply_inverse(frame[e].astype(np.float64), w),
                                       atol=1e-5)
    two = np.stack([loc, -loc])
    got2 = finger_points(T(two), T(poses)).numpy()
    np.testing.assert_allclose(got2[0, F:], apply_pose(poses[0, 1].astype(np.float64), -loc), atol=1e-5)


def policy_cloud_numpy(loc2, fposes, frame, aff, pts=None, part=None, ids=None, poses=None, xyz=None, flag=None):
    """float64 NumPy twin of policy_cloud: [E, N + 2F, 6]."""
    E, F = fposes.shape[0], loc2.shape[1]
    N = xyz.shape[1] if xyz is not None else pts.shape[1]
    out = np.zeros((E, N + 2 * F, 6))
    for e in range(E):
        inv = (lambda w: w) if frame is None else (lambda w, f=frame[e].astype(np.float64): apply_inverse(f, w))
        if xyz is not None:
            out[e, :N, :3], out[e, :N, 3] = xyz[e], flag[e]
        else:
            k = ids[e]
            for n in range(N):
                pslot = int(np.clip(part[k, n], 0, poses.shape[1] - 1))
                out[e, n, :3] = inv(apply_pose(poses[e, pslot].astype(np.float64), pts[k, n][None]))[0]
                out[e, n, 3] = float(part[k, n] != 0)
        out[e, :N, 4] = 0.0 if aff is None else aff[e]
        for f in range(2):
            out[e, N + f * F:N + (f + 1) * F, :3] = inv(apply_pose(fposes[e, f].astype(np.float64), loc2[f]))
        out[e, N:, 5] = 1.0
    return out


def _presampled_case(seed: int, N: int):
    """Inputs of a pre-sampled policy_cloud call: 3 objects of N points, 5 envs, 4 points per
    finger, 2 part slots; (pts, part, ids, poses, loc2, fposes, frame, aff)."""
    rng = np.random.default_rng(seed)
    K, E, F, P = 3, 5, 4, 2
    pts = rng.normal(size=(K, N, 3)).astype(np.float32)
    part = rng.integers(0, 2, (K, N)).astype(np.int32)
    ids = np.array([2, 0, 1, 2, 0], np.int32)
    poses = random_poses(rng, E * P).reshape(E, P, 7)
    loc2 = rng.normal(size=(2, F, 3)).astype(np.float32) * 0.01
    fposes = random_poses(rng, 2 * E).reshape(E, 2, 7)
    frame = random_poses(rng, E)
    aff = rng.random((E, N)).astype(np.float32)
    return pts, part, ids, poses, loc2, fposes, frame, aff


@pytest.mark.parametrize("tpp", [1, 2, "tile"])
def test_policy_cloud_presampled_against_numpy(tpp):
    N, E, F = 40, 5, 4
    pts, part, ids, poses, loc2, fposes, frame, aff = _presampled_case(3, N)
    part[0, :3] = [0, 1, 5]  # an out-of-range slot is clamped to the last part
    got = policy_cloud(T(loc2), T(fposes), points=T(pts), point_part=T(part), object_ids=T(ids),
                       part_poses_world=T(poses), affordance=T(aff), frame_pose_world=T(frame),
                       threads_per_point=tpp).numpy()
    want = policy_cloud_numpy(loc2, fposes, frame, aff, pts=pts, part=part, ids=ids, poses=poses)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # env 1 shows object 0: slot 0 -> base flag 0, slot 1 -> part flag 1, slot 5 -> clamped to the part
    np.testing.assert_array_equal(got[1, :3, 3], [0.0, 1.0, 1.0])
    # same xyz as the two separate kernels it replaces; no affordance -> channel 4 is zero
    sep = transform_points_by_part(T(pts), T(part), T(ids), T(poses), frame_pose_world=T(frame)).numpy()
    np.testing.assert_allclose(got[:, :N, :3], sep, atol=1e-6)
    fing = finger_points(T(loc2), T(fposes), frame_pose_world=T(frame)).numpy()
    np.testing.assert_allclose(got[:, N:, :3], fing, atol=1e-6)
    no_aff = policy_cloud(T(loc2), T(fposes), points=T(pts), point_part=T(part), object_ids=T(ids),
                          part_poses_world=T(poses), threads_per_point=tpp).numpy()
    assert (no_aff[..., 4] == 0).all()
    np.testing.assert_allclose(no_aff, policy_cloud_numpy(loc2, fposes, None, None, pts=pts, part=part, ids=ids,
                                                          poses=poses), atol=1e-5)
    out = torch.full((E, N + 2 * F, 6), 7.0)
    assert policy_cloud(T(loc2), T(fposes), points=T(pts), point_part=T(part), object_ids=T(ids),
                        part_poses_world=T(poses), out=out, threads_per_point=tpp) is out
    assert not (out == 7.0).any()  # every channel of every point written
    with pytest.raises(ValueError, match="threads_per_point must be 1, 2 or 'tile', got 4"):
        policy_cloud(T(loc2), T(fposes), points=T(pts), point_part=T(part), object_ids=T(ids),
                     part_poses_world=T(poses), threads_per_point=4)


@pytest.mark.skipif(not hasattr(wp.config, "enable_cpu_blocks"), reason="CPU tile blocks need Warp >= 1.20")
def test_policy_cloud_tile_layout_with_real_blocks():
    """The tiled layout with 128-thread blocks as on a GPU (Warp's CPU blocks): 308 points per env
    make two full blocks and a partial one, whose rows past the env's end must not spill into the
    next env."""
    pts, part, ids, poses, loc2, fposes, frame, aff = _presampled_case(5, 300)
    wp.config.enable_cpu_blocks = True
    try:
        got = policy_cloud(T(loc2), T(fposes), points=T(pts), point_part=T(part), object_ids=T(ids),
                           part_poses_world=T(poses), affordance=T(aff), frame_pose_world=T(frame),
                           threads_per_point="tile").numpy()
    finally:
        wp.config.enable_cpu_blocks = False
    want = policy_cloud_numpy(loc2, fposes, frame, aff, pts=pts, part=part, ids=ids, poses=poses)
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("tpp", [1, 2, "tile"])
def test_policy_cloud_given_xyz_one_point_and_empty(tpp):
    rng = np.random.default_rng(4)
    E, F = 2, 3
    loc2 = rng.normal(size=(2, F, 3)).astype(np.float32) * 0.01
    fposes = random_poses(rng, 2 * E).reshape(E, 2, 7)
    frame = random_poses(rng, E)
    xyz = rng.normal(size=(E, 1, 3)).astype(np.float32)  # one object point per env
    flag = np.array([[1.0], [0.0]], np.float32)
    aff = np.array([[0.25], [1.0]], np.float32)
    got = policy_cloud(T(loc2), T(fposes), object_xyz=T(xyz), object_part_flag=T(flag) > 0.5, affordance=T(aff),
                       frame_pose_world=T(frame), threads_per_point=tpp).numpy()
    np.testing.assert_allclose(got, policy_cloud_numpy(loc2, fposes, frame, aff, xyz=xyz, flag=flag), atol=1e-5)
    np.testing.assert_array_equal(got[:, 0, :3], xyz[:, 0])  # given xyz is taken as is (no frame change)
    # no envs: an empty result, no launch
    empty = policy_cloud(T(loc2), T(fposes[:0]), object_xyz=T(xyz[:0]), object_part_flag=T(flag[:0]))
    assert empty.shape == (0, 1 + 2 * F, 6)
    # bad input names the argument
    with pytest.raises(ValueError, match="object_part_flag"):
        policy_cloud(T(loc2), T(fposes), object_xyz=T(xyz))
    with pytest.raises(ValueError, match="affordance"):
        policy_cloud(T(loc2), T(fposes), object_xyz=T(xyz), object_part_flag=T(flag), affordance=T(aff[:, :0]))
    with pytest.raises(ValueError, match="part_poses_world"):
        policy_cloud(T(loc2), T(fposes), points=T(xyz))


# ---------------------------------------------------------------- ray casting


BOXES = [  # object 0: (centre, half extents) per part slot, part frame
    [((0.0, 0.0, 0.5), (0.1, 0.3, 0.3)), ((0.3, 0.0, 0.5), (0.05, 0.05, 0.05))],
]
H = W = 24


def box_mesh(c, h):
    m = trimesh.creation.box(extents=2 * np.asarray(h))
    m.apply_translation(c)
    return m


def raycast_numpy(part_poses, cam_pose, rays, max_dist=10.0):
    """Slab-method twin for axis-aligned boxes in their part frames (no rotation of the parts)."""
    o = apply_pose(cam_pose.astype(np.float64), rays[:, :, 0].reshape(-1, 3))
    d = rays[:, :, 1].reshape(-1, 3) @ quat_to_matrix(cam_pose[3:].astype(np.float64)).T
    best = np.full(len(o), max_dist)
    lab = np.zeros(len(o), np.int32)
    for p, (c, h) in enumerate(BOXES[0]):
        lo = np.asarray(c) - h + part_poses[p, :3]
        hi = np.asarray(c) + h + part_poses[p, :3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tn = np.minimum(t1, t2).max(1)
        tf = np.maximum(t1, t2).min(1)
        hit = (tn <= tf) & (tn > 0) & (tn < best)
        best[hit] = tn[hit]
        lab[hit] = p + 1
    return np.where(lab > 0, best, 0.0).reshape(H, W), lab.reshape(H, W)


@pytest.fixture(scope="module")
def scene():
    meshes = PartMeshes([[box_mesh(*b) for b in BOXES[0]]], device="cpu")
    rays = pinhole_rays(W, H, fx=W, fy=W, cx=W / 2, cy=H / 2)
    cam = look_at_pose((-1.0, 0.0, 0.5), (0.0, 0.0, 0.5))
    ident = np.array([0, 0, 0, 0, 0, 0, 1], np.float32)
    # env 0: moving box hidden behind the base; env 1: moving box slid sideways, visible
    parts = np.stack([np.stack([ident, ident]), np.stack([ident, ident + [0, 0.6, 0, 0, 0, 0, 0]])])
    cams = np.stack([cam[None], cam[None]])  # [E=2, V=1, 7]
    return meshes, rays, parts.astype(np.float32), cams.astype(np.float32)


def test_pinhole_rays_and_look_at():
    r = pinhole_rays(4, 2, 4.0, 4.0, 2.0, 1.0).numpy()
    assert r.shape == (2, 4, 2, 3)
    np.testing.assert_allclose(np.linalg.norm(r[:, :, 1], axis=-1), 1.0, rtol=1e-6)
    assert np.all(r[:, :, 1, 2] < 0) and np.all(r[:, :, 0] == 0)  # opengl: looking along -z
    assert np.all(pinhole_rays(4, 2, 4.0, 4.0, 2.0, 1.0, convention="opencv").numpy()[:, :, 1, 2] > 0)
    for conv in ("opengl", "opencv"):
        pose = look_at_pose((1, 2, 3), (1, 5, 3), convention=conv)
        fwd = quat_to_matrix(pose[3:]) @ ([0, 0, -1] if conv == "opengl" else [0, 0, 1])
        np.testing.assert_allclose(fwd, [0, 1, 0], atol=1e-6)


def test_raycast_against_numpy_twin(scene):
    meshes, rays, parts, cams = scene
    depth, labels = raycast_depth_labels(meshes, T(np.zeros(2, np.int32)), T(parts), T(cams), rays)
    assert depth.shape == (2, 1, H, W) and labels.dtype == torch.int32
    for e in range(2):
        ref_d, ref_l = raycast_numpy(parts[e], cams[e, 0], rays.numpy())
        same = labels[e, 0].numpy() == ref_l
        assert same.mean() > 0.98  # grazing edge pixels may differ
        # the moving part is a few pixels: count them exactly (the 2 % above would hide them all)
        assert int((labels[e, 0].numpy() == 2).sum()) == int((ref_l == 2).sum())
        both = same & (ref_l > 0)
        np.testing.assert_allclose(depth[e, 0].numpy()[both], ref_d[both], atol=1e-4)
    assert not np.any(labels[0].numpy() == 2)  # hidden behind the base
    assert np.any(labels[1].numpy() == 2)


def test_hidden_point_absent_from_cloud(scene):
    meshes, rays, parts, cams = scene
    out = raycast_point_cloud(meshes, T(np.zeros(2, np.int32)), T(parts), T(cams), rays, capacity=H * W,
                              num_points=64, method="fps")
    pts, lab, mask = out["points"].numpy(), out["labels"].numpy(), out["mask"].numpy()
    assert pts.shape == (2, 64, 3) and mask.all()
    assert not np.any(lab[0] == 2)
    # env 1: the moving box's points lie on the slid box's visible surface
    vis = pts[1][lab[1] == 2]
    assert len(vis) > 0
    c = np.array(BOXES[0][1][0]) + [0, 0.6, 0]
    assert np.all(np.abs(vis - c) <= np.array(BOXES[0][1][1]) + 1e-4)
    # every base point lies on the base box's front face x = -0.1 (seen from x = -1)
    base = pts[0][lab[0] == 1]
    np.testing.assert_allclose(base[:, 0], -0.1, atol=1e-4)


def backproject_numpy(depth, labels, rays, cams, cap, frame=None):
    E, V = depth.shape[:2]
    pts = np.zeros((E, cap, 3), np.float32)
    lab = np.zeros((E, cap), np.int32)
    cnt = np.zeros(E, np.int32)
    for e in range(E):
        rows = []
        for v in range(V):
            ok = (labels[e, v] > 0) & (depth[e, v] > 0)
            pc = rays[:, :, 0][ok] + depth[e, v][ok][:, None] * rays[:, :, 1][ok]
            w = apply_pose(cams[e, v].astype(np.float64), pc)
            if frame is not None:
                w = apply_inverse(frame[e].astype(np.float64), w)
            rows.append((w, labels[e, v][ok]))
        P = np.concatenate([r[0] for r in rows])
        Lb = np.concatenate([r[1] for r in rows])
        cnt[e] = len(P)
        k = min(len(P), cap)
        pts[e, :k], lab[e, :k] = P[:k], Lb[:k]
    return pts, lab, cnt


def test_backproject_compaction_against_numpy():
    rng = np.random.default_rng(4)
    E, V, h, w = 3, 2, 5, 6
    depth = rng.uniform(0.5, 2.0, (E, V, h, w)).astype(np.float32)
    labels = rng.integers(0, 3, (E, V, h, w)).astype(np.int32)
    depth[rng.random(depth.shape) < 0.1] = 0.0  # no depth -> dropped even if labelled
    labels[2] = 0  # an env without points
    rays = pinhole_rays(w, h, 5.0, 5.0, 3.0, 2.5).numpy()
    cams = random_poses(rng, E * V).reshape(E, V, 7)
    frame = random_poses(rng, E)
    for cap in (4, 60):
        got = backproject(T(depth), T(labels), T(rays), T(cams), cap, frame_pose_world=T(frame))
        ref = backproject_numpy(depth, labels, rays, cams, cap, frame)
        np.testing.assert_array_equal(got[2].numpy(), ref[2])
        np.testing.assert_array_equal(got[1].numpy(), ref[1])
        np.testing.assert_allclose(got[0].numpy(), ref[0], atol=1e-5)


def test_labels_from_shape_index():
    ids = np.array([[0, 3, 0xFFFFFFFF], [1, 2, 7]], np.uint32)
    lut = np.array([0, 2, 2, 1], np.int32)
    got = labels_from_shape_index(torch.from_numpy(ids.view(np.int32)), T(lut)).numpy()
    np.testing.assert_array_equal(got, [[0, 1, 0], [2, 2, 0]])


# ---------------------------------------------------------------- sampling to a fixed N


def test_sample_cloud_uniform_padding_and_empty():
    rng = np.random.default_rng(5)
    E, C, N = 4, 300, 64
    pts = rng.normal(size=(E, C, 3)).astype(np.float32)
    lab = rng.integers(1, 3, (E, C)).astype(np.int32)
    counts = np.array([500, 100, 10, 0], np.int32)  # > C (clamped), >= N, < N, empty
    out = sample_cloud(T(pts), T(counts), N, method="uniform", seed=3, labels=T(lab))
    idx, mask = out["indices"].numpy(), out["mask"].numpy()
    for e, m in enumerate([300, 100]):
        assert len(set(idx[e].tolist())) == N and idx[e].max() < m and mask[e].all()
        a = np.arange(N) * m // N
        assert np.all((idx[e] >= a) & (idx[e] < (np.arange(1, N + 1) * m // N)))  # one per stratum
    np.testing.assert_array_equal(idx[2], np.arange(N) % 10)
    np.testing.assert_array_equal(mask[2], np.arange(N) < 10)
    assert not mask[3].any() and np.all(out["points"][3].numpy() == 0) and np.all(out["labels"][3].numpy() == 0)
    np.testing.assert_array_equal(out["points"][:3].numpy(), np.take_along_axis(pts[:3], idx[:3, :, None], 1))
    np.testing.assert_array_equal(out["labels"][:3].numpy(), np.take_along_axis(lab[:3], idx[:3], 1))
    again = sample_cloud(T(pts), T(counts), N, method="uniform", seed=3)["indices"].numpy()
    other = sample_cloud(T(pts), T(counts), N, method="uniform", seed=4)["indices"].numpy()
    np.testing.assert_array_equal(again, idx)
    assert not np.array_equal(other[:2], idx[:2])


def test_sample_cloud_fps_matches_fps_on_valid_prefix():
    rng = np.random.default_rng(6)
    pts = rng.normal(size=(2, 80, 3)).astype(np.float32)
    counts = np.array([80, 30], np.int32)
    out = sample_cloud(T(pts), T(counts), 40, method="fps")
    ref, ref_mask = farthest_point_sample(T(pts), 40, valid_counts=T(counts), return_mask=True)
    np.testing.assert_array_equal(out["indices"].numpy(), ref.numpy())
    np.testing.assert_array_equal(out["mask"].numpy(), ref_mask.numpy())
    assert out["mask"][1].sum() == 30


def test_batched_object_clouds_equal_one_call_per_object():
    """The env samples all objects' canonical clouds with one ragged FPS launch: same as per object."""
    import numpy as np

    from conftest import shipped
    from warp_afford.clouds import CloudCfg, sample_object_cloud, sample_object_clouds

    objs = [shipped("door")[0], shipped("drawer")[3], shipped("door")[5]] + list(shipped("drawer")[10:16])
    cfg = CloudCfg(num_points=128, num_surface=512)  # 9 objects: the threaded path
    pts, masks = sample_object_clouds(objs, cfg, np.random.default_rng(7))
    rng = np.random.default_rng(7)
    for k, o in enumerate(objs):
        p, m = sample_object_cloud(o, cfg, rng)
        assert np.array_equal(p, pts[k]) and np.array_equal(m, masks[k])
    assert pts.shape == (9, 128, 3) and masks.any(1).all() and (~masks).any(1).all()


def test_uniform_seed_offset_changes_samples_like_seed():
    from warp_afford.kernels import sample_cloud
    pts = torch.rand(2, 300, 3)
    counts = torch.tensor([300, 200], dtype=torch.int32)
    a = sample_cloud(pts, counts, 64, seed=3, seed_offset=torch.tensor([0], dtype=torch.int32))["indices"]
    b = sample_cloud(pts, counts, 64, seed=3, seed_offset=torch.tensor([5], dtype=torch.int32))["indices"]
    c = sample_cloud(pts, counts, 64, seed=8)["indices"]
    assert not torch.equal(a, b) and torch.equal(b, c)


def test_transform_points_out_holds_the_values():
    from warp_afford.kernels import transform_points
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(rng.normal(size=(2, 7, 3)).astype(np.float32))
    ids = torch.tensor([1, 0, 1], dtype=torch.int32)
    q = rng.normal(size=(3, 4)); q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = torch.from_numpy(np.c_[rng.normal(size=(3, 3)), q].astype(np.float32))
    out = torch.zeros(3, 7, 3)
    ret = transform_points(pts, ids, pose, out=out)
    assert ret is out and torch.equal(out, transform_points(pts, ids, pose))


def test_raycast_rotated_part_and_max_dist():
    from warp_afford.kernels import PartMeshes, look_at_pose, pinhole_rays, raycast_depth_labels
    import trimesh
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation((0.0, 0.5, 0.0))  # part frame: box centred at y = 0.5
    meshes = PartMeshes([[None, box]])
    rays = pinhole_rays(1, 1, 1.0, 1.0, 0.5, 0.5)  # one central ray
    cam = torch.from_numpy(look_at_pose((-2.0, 0.0, 0.0), (0.0, 0.0, 0.0))[None, None])
    ident = [0, 0, 0, 0, 0, 0, 1.0]
    a = np.pi / 2  # rotate the part by -90 deg about z: the box moves to x = +0.5, on the camera's axis
    rot = [0, 0, 0, 0, 0, np.sin(-a / 2), np.cos(-a / 2)]
    parts = torch.tensor([[ident, rot]], dtype=torch.float32)
    d, lab = raycast_depth_labels(meshes, torch.zeros(1, dtype=torch.int32), parts, cam, rays)
    assert lab.item() == 2 and abs(d.item() - 2.4) < 1e-4
    d, lab = raycast_depth_labels(meshes, torch.zeros(1, dtype=torch.int32), parts, cam, rays, max_dist=2.0)
    assert lab.item() == 0 and d.item() == 0.0
