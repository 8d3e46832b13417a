"""USD export of scenes and rollouts (warp_afford.usd_export) on a tiny CPU env, checked with pxr."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom  # noqa: E402

from warp_afford import usd_export as ue  # noqa: E402

NUM_POINTS = 256


@pytest.fixture(scope="module")
def env():
    import warp as wp

    from warp_afford import make_env
    from warp_afford.assets import shipped_split

    wp.config.quiet = True
    objs = shipped_split("door", "train")[:2]
    return make_env("close_door", 2, device="cpu", objects=objs, cloud__num_points=NUM_POINTS,
                    cloud__num_surface=1024)


def _xf(stage, path, t) -> np.ndarray:
    return np.array(UsdGeom.Xformable(stage.GetPrimAtPath(path)).ComputeLocalToWorldTransform(t), dtype=np.float64)


def _visible(stage, path, t) -> bool:
    return UsdGeom.Imageable(stage.GetPrimAtPath(path)).ComputeVisibility(t) != UsdGeom.Tokens.invisible


def _expected_shape_pos(env, shape: int, offset) -> np.ndarray:
    """World position of a shape's origin from env.state (+ the export's grid offset)."""
    from warp_afford import tmath

    body = int(env.model.shape_body.numpy()[shape])
    xf = torch.as_tensor(env.model.shape_transform.numpy()[shape], dtype=torch.float32)
    pose = torch.as_tensor(env.state.body_q.numpy()[body], dtype=torch.float32)
    return tmath.transform_point(pose[None], xf[None, :3])[0].numpy() + np.asarray(offset)


def test_world_subset_rollout(env, tmp_path):
    env.reset()
    path = ue.record_rollout(env, tmp_path / "w1.usda", "scripted", 3, worlds=[1], points=True)
    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == 3
    meta = dict(stage.GetRootLayer().customLayerData)["warp_afford"]
    assert list(meta["worlds"]) == [1] and meta["task"] == "close_door"
    assert np.allclose(meta["world_offsets"][0], 0.0)  # a single exported world sits at its own place

    # Only world 1's shapes (plus the shared ground) were written.
    assert ue.find_shape_prims(stage, world=0) == []
    w1 = ue.find_shape_prims(stage, world=1)
    assert len(w1) > 10
    # The arm moved under the scripted policy: the hand's transform is time-sampled and changes.
    hand = ue.find_shape_prims(stage, world=1, body="panda_link7")[0]
    assert not np.allclose(_xf(stage, hand, 0), _xf(stage, hand, 3), atol=1e-5)
    # The last frame matches env.state (world frame, zero offset), e.g. for the door's part.
    part = ue.find_shape_prims(stage, world=1, role="part")[0]
    shape = stage.GetPrimAtPath(part).GetCustomDataByKey("warp_afford")["shape"]
    np.testing.assert_allclose(_xf(stage, part, 3)[3, :3], _expected_shape_pos(env, shape, 0.0), atol=1e-4)

    # Point cloud of world 1: time-sampled, one point per cloud point, in the world frame.
    pts = UsdGeom.Points(stage.GetPrimAtPath("/root/clouds/world_1"))
    assert pts and list(pts.GetPointsAttr().GetTimeSamples()) == [0.0, 1.0, 2.0, 3.0]
    cloud = env.get_observations()["points"][1].numpy()
    xyz = np.array(pts.GetPointsAttr().Get(3))
    np.testing.assert_allclose(xyz, cloud[:, :3] + env.mount_world[1].numpy(), atol=1e-4)
    assert len(xyz) > NUM_POINTS  # object points + finger points
    assert len(pts.GetDisplayColorPrimvar().Get(3)) == len(xyz)
    assert not stage.GetPrimAtPath("/root/clouds/world_0")


def test_all_worlds_offsets_separate_worlds(env, tmp_path):
    env.reset()
    path = ue.record_rollout(env, tmp_path / "all.usdc", "zero", 2, spacing=2.5)
    stage = Usd.Stage.Open(str(path))
    assert stage.GetEndTimeCode() == 2
    meta = dict(stage.GetRootLayer().customLayerData)["warp_afford"]
    assert list(meta["worlds"]) == [0, 1]
    off = np.array(meta["world_offsets"])
    np.testing.assert_allclose(off[1] - off[0], [2.5, 0.0, 0.0], atol=1e-6)
    xs = []
    for w in (0, 1):
        import newton

        types = env.model.shape_type.numpy()
        prims = [p for p in ue.find_shape_prims(stage, world=w) if _visible(stage, p, 2)
                 and types[stage.GetPrimAtPath(p).GetCustomDataByKey("warp_afford")["shape"]] != newton.GeoType.PLANE]
        assert len(prims) > 10
        pos = np.array([_xf(stage, p, 2)[3, :3] for p in prims])
        xs.append(pos[:, 0])
        # Every visible shape sits at its simulated place plus its world's offset.
        for p in prims[:: max(1, len(prims) // 8)]:
            s = stage.GetPrimAtPath(p).GetCustomDataByKey("warp_afford")["shape"]
            np.testing.assert_allclose(_xf(stage, p, 2)[3, :3], _expected_shape_pos(env, s, off[w]), atol=1e-4)
    # In the simulation both worlds overlap; in the file world 0 lies entirely left of world 1.
    assert xs[0].max() < xs[1].min()


def test_part_prim_follows_joint_motion(env, tmp_path):
    import newton
    import warp as wp

    env.reset()
    q = wp.to_torch(env.state.joint_q).view(env.num_envs, -1)
    lo, hi = env.part_q_lower[1].item(), env.part_q_upper[1].item()
    with ue.RolloutRecorder(env, tmp_path / "joint.usda", worlds=[1]) as rec:
        for frac in (0.1, 0.5, 0.9):
            q[1, env.scene.part_dof_local] = lo + frac * (hi - lo)
            newton.eval_fk(env.model, env.state.joint_q, env.state.joint_qd, env.state)
            rec.record()
    stage = Usd.Stage.Open(str(rec.path))
    assert stage.GetEndTimeCode() == 3
    part = ue.find_shape_prims(stage, world=1, role="part")
    base = ue.find_shape_prims(stage, world=1, role="base")
    assert part and base
    p1, p3 = _xf(stage, part[0], 1), _xf(stage, part[0], 3)
    assert not np.allclose(p1, p3, atol=1e-4)
    # A revolute door: the part's rotation changes by the joint motion (0.8 of its range).
    r = p1[:3, :3].T @ p3[:3, :3]
    angle = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    assert angle == pytest.approx(0.8 * (hi - lo), abs=1e-3)
    np.testing.assert_allclose(_xf(stage, base[0], 1), _xf(stage, base[0], 3), atol=1e-6)  # the base is fixed
    env.reset()


def test_export_scene_single_frame(env, tmp_path):
    path = ue.export_scene(env, tmp_path / "sub" / "scene.usda", worlds=[0])
    assert path.exists()
    stage = Usd.Stage.Open(str(path))
    assert stage.GetEndTimeCode() == 0
    assert ue.find_shape_prims(stage, world=0) and not ue.find_shape_prims(stage, world=1)
    # Pruned: only prototypes that the exported instances reference remain.
    used = {str(r.primPath) for prim in stage.Traverse() for spec in prim.GetPrimStack()
            for r in spec.referenceList.GetAddedOrExplicitItems()}
    protos = {str(c.GetPath()) for c in stage.GetPrimAtPath("/root/geometry").GetChildren()}
    assert protos and protos <= used


def test_bad_worlds_and_paths(env, tmp_path):
    with pytest.raises(ValueError, match=r"world index 5 .*2 worlds"):
        ue.export_scene(env, tmp_path / "x.usda", worlds=[0, 5])
    with pytest.raises(ValueError, match=r"world index -1"):
        ue.RolloutRecorder(env, tmp_path / "x.usda", worlds=[-1])
    with pytest.raises(ValueError, match=r"'a'"):
        ue.export_scene(env, tmp_path / "x.usda", worlds=["a"])
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    bad = blocker / "sub" / "scene.usda"
    with pytest.raises(OSError, match="a_file"):
        ue.export_scene(env, bad)
    with pytest.raises(ValueError, match=r"scene\.txt"):
        ue.export_scene(env, tmp_path / "scene.txt")
    with pytest.raises(ValueError, match="policy='walk'"):
        ue.record_rollout(env, tmp_path / "y.usda", "walk", 1)


def test_add_points_and_colors(tmp_path):
    c = ue.affordance_colors([0.0, 0.5, 1.0])
    np.testing.assert_allclose(c[0], [0.0, 0.0, 0.5])  # low: blue
    np.testing.assert_allclose(c[2], [0.5, 0.0, 0.0])  # high: red
    assert c[1, 1] == 1.0  # middle: green
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    path = tmp_path / "aff.usda"
    prim = ue.add_points(path, pts, ue.affordance_colors(rng.random(50)), "/affordance/obj0")
    stage = Usd.Stage.Open(str(path))
    p = UsdGeom.Points(stage.GetPrimAtPath(prim))
    np.testing.assert_allclose(np.array(p.GetPointsAttr().Get()), pts, atol=1e-6)
    assert p.GetDisplayColorPrimvar().GetInterpolation() == UsdGeom.Tokens.vertex
    with pytest.raises(ValueError, match="shape"):
        ue.add_points(stage, pts[:, :2], None, "/bad")
