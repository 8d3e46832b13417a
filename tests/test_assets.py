"""Tests of warp_afford.assets: procedural cabinets, USD I/O, PartNet-Mobility loader, shipped set."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from warp_afford.assets import (
    BASE_BOX_SLOTS,
    FAMILIES,
    PART_BOX_SLOTS,
    generate,
    generate_set,
    load_objects,
    object_digest,
    pad_boxes,
    read_object_usd,
    shipped_split,
    write_object_usd,
)
from warp_afford.assets import build_shipped, partnet, procedural
from warp_afford.assets.spec import ArticulatedObject, Box, Part, quat_to_matrix

REPO = Path(__file__).resolve().parent.parent
ASSETS = REPO / "assets_usd"


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def obbs(boxes: list[Box], T=np.eye(4)):
    """Boxes in a frame T (4x4) -> (centres [N, 3], rotations [N, 3, 3] (columns = box axes), halves [N, 3])."""
    R = np.stack([T[:3, :3] @ quat_to_matrix(b.quat_xyzw) for b in boxes])
    c = np.stack([T[:3, :3] @ b.center + T[:3, 3] for b in boxes])
    h = np.stack([b.half_extents for b in boxes])
    return c, R, h


def obb_overlaps(A, B, margin: float) -> np.ndarray:
    """bool [N, M]: separating-axis test of every pair of oriented boxes, each grown by ``margin`` along
    its own axes (so False means the boxes are more than ~2 * margin apart)."""
    ca, Ra, ha = A
    cb, Rb, hb = B
    ha, hb = ha + margin, hb + margin
    N, M = len(ca), len(cb)
    Ra_ = np.broadcast_to(Ra[:, None], (N, M, 3, 3))
    Rb_ = np.broadcast_to(Rb[None], (N, M, 3, 3))
    Ax, Bx = Ra_.swapaxes(-1, -2), Rb_.swapaxes(-1, -2)  # [N, M, 3 (box axis), 3 (xyz)]
    cross = np.cross(Ax[..., :, None, :], Bx[..., None, :, :]).reshape(N, M, 9, 3)
    n = np.linalg.norm(cross, axis=-1, keepdims=True)
    cross = np.where(n > 1e-9, cross / np.maximum(n, 1e-12), 0.0)
    axes = np.concatenate([Ax, Bx, cross], axis=2)  # [N, M, 15, 3]
    d = (cb[None] - ca[:, None])[:, :, None, :]
    dist = np.abs(np.sum(axes * d, axis=-1))
    ra = np.sum(ha[:, None, None, :] * np.abs(np.einsum("nmkj,nmji->nmki", axes, Ra_)), axis=-1)
    rb = np.sum(hb[None, :, None, :] * np.abs(np.einsum("nmkj,nmji->nmki", axes, Rb_)), axis=-1)
    separated = np.any(dist > ra + rb, axis=-1)
    return ~separated


def penetrations(obj: ArticulatedObject, qs, margin: float = 0.0005) -> list[tuple[float, int, int]]:
    """(q, moving box index, base box index) of every overlapping pair at the joint values ``qs``."""
    B = obbs(obj.base.boxes)
    out = []
    for q in qs:
        hit = obb_overlaps(obbs(obj.moving.boxes, obj.part_pose_at(q)), B, margin)
        out += [(float(q), int(i), int(j)) for i, j in zip(*np.nonzero(hit))]
    return out


def lowest_point(obj: ArticulatedObject, q: float) -> float:
    c, R, h = obbs(obj.moving.boxes, obj.part_pose_at(q))
    return float(np.min(c[:, 2] - np.sum(np.abs(R[:, 2, :]) * h, axis=-1)))


def sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def shipped_mem():
    """All shipped splits generated in memory: {(category, split): [objects]}."""
    return {(c, s): build_shipped.shipped_objects(c, s) for c in build_shipped.SPLITS for s in build_shipped.SPLITS[c]}


@pytest.fixture(scope="module")
def all_objects(shipped_mem):
    extra = [generate(f, s) for f in FAMILIES for s in range(6)]
    return [o for objs in shipped_mem.values() for o in objs] + extra


# --------------------------------------------------------------------------------------------
# Procedural generator
# --------------------------------------------------------------------------------------------


def test_families_and_variants():
    assert set(FAMILIES) >= {"door_left", "door_right", "two_doors", "drawer", "drawer_with_door"}
    variants = {generate(f, s).variant for f in FAMILIES for s in range(8)}
    assert variants == {"door_left", "door_right", "two_doors_left", "two_doors_right", "drawer", "drawer_with_door"}
    o = generate("two_doors", 5, target="right")
    assert o.variant == "two_doors_right" and o.name == "two_doors_right_5"
    assert generate("door_left", 0).category == "door" and generate("drawer", 0).category == "drawer"
    with pytest.raises(ValueError, match="Unknown family"):
        generate("stapler", 0)
    with pytest.raises(ValueError, match="unknown parameter"):
        generate("door_left", 0, colour="red")
    with pytest.raises(ValueError, match="Unknown category"):
        generate_set("chair", 3, 0)


def test_determinism():
    for f in FAMILIES:
        a, b = generate(f, 123), generate(f, 123)
        assert object_digest(a) == object_digest(b)
        assert object_digest(a) != object_digest(generate(f, 124))
    assert [o.name for o in generate_set("door", 8, 7)] == [o.name for o in generate_set("door", 8, 7)]
    # An override changes only that parameter.
    a, b = generate("drawer", 9), generate("drawer", 9, width=0.5)
    pa, pb = a.extra["params"], b.extra["params"]
    assert pb["width"] == 0.5 and {k: v for k, v in pa.items() if k != "width"} == {k: v for k, v in pb.items() if k != "width"}
    # yes/no overrides read as such (bool("False") is True), and a bad one is named
    for v, want in (("False", False), ("true", True), (0, False), (True, True)):
        assert generate("drawer", 9, plinth=v).extra["params"]["plinth"] is want
    with pytest.raises(ValueError, match="override 'maybe' is not a yes/no value"):
        generate("drawer", 9, plinth="maybe")


def test_parameter_ranges_and_joint_conventions(all_objects):
    types = set()
    for o in all_objects:
        p = o.extra["params"]
        assert 0.35 <= p["width"] <= 0.9 and 0.3 <= p["depth"] <= 0.6 and 0.35 <= p["height"] <= 1.0
        assert 0.01 <= p["wall"] <= 0.025
        lo, hi = o.base.surface_mesh().bounds
        assert np.allclose([0.5 * (lo[1] + hi[1]), lo[2]], 0.0, atol=1e-9)  # bottom centre (y, z)
        assert o.joint_limits[0] == 0.0
        types.add(o.handle_type)
        R = quat_to_matrix(o.part_pose_o[3:])
        axis_o = R @ o.joint_axis_p
        if o.category == "door":
            assert o.joint_type == "revolute" and 1.57 <= o.joint_limits[1] <= 2.0
            assert np.allclose(np.abs(axis_o), [0, 0, 1])
            # +q moves the handle towards -x (opening towards the robot).
            h0 = o.part_pose_at(0.0) @ np.r_[o.handle_center_p, 1]
            h1 = o.part_pose_at(0.3) @ np.r_[o.handle_center_p, 1]
            assert h1[0] < h0[0] - 0.01
            hinge_left = o.variant.endswith("left")
            assert np.allclose(axis_o, [0, 0, -1.0 if hinge_left else 1.0])
            assert (o.part_pose_o[1] > 0) == hinge_left
        else:
            assert o.joint_type == "prismatic" and np.allclose(axis_o, [-1, 0, 0])
            depth = o.extra["params"]["depth"]
            assert 0.3 * depth < o.joint_limits[1] < 0.8 * depth
    assert types == {"bar", "loop", "knob"}


def test_slot_counts_equal_per_joint_type(all_objects):
    for jt in ("revolute", "prismatic"):
        objs = [o for o in all_objects if o.joint_type == jt]
        assert objs
        assert {len(o.base.boxes) for o in objs} == {BASE_BOX_SLOTS[jt]}
        assert {len(o.moving.boxes) for o in objs} == {PART_BOX_SLOTS[jt]}
        assert not any(o.base.meshes or o.moving.meshes for o in objs)
    for o in all_objects:
        for part, key in ((o.base, "base"), (o.moving, "moving")):
            n_pad = o.extra["pad"][key]
            first = part.boxes[0]
            for b in part.boxes[len(part.boxes) - n_pad :]:
                # Padding hides inside the first box.
                assert np.all(np.abs(b.center - first.center) + b.half_extents < first.half_extents)
            # The visual mesh covers the real boxes only.
            assert len(part.visual.vertices) == 8 * (len(part.boxes) - n_pad)


def test_pad_boxes():
    p = Part(boxes=[Box((0, 0, 0), (0.1, 0.1, 0.01))])
    assert len(pad_boxes(p, 4).boxes) == 4
    assert np.allclose(p.boxes[3].half_extents, procedural.PAD_HALF_EXTENT)
    with pytest.raises(ValueError, match="more than"):
        pad_boxes(p, 2)
    with pytest.raises(ValueError, match="without boxes"):
        pad_boxes(Part(), 1)
    with pytest.raises(ValueError, match="too small"):
        pad_boxes(Part(boxes=[Box((0, 0, 0), (0.1, 0.1, 0.001))]), 2)


def test_no_penetration_over_the_joint_range(all_objects):
    for o in all_objects:
        qs = np.linspace(0.0, o.joint_limits[1], 9)
        assert penetrations(o, qs) == [], o.name
        assert min(lowest_point(o, q) for q in qs) >= procedural.GAP - 1e-9, o.name


def test_penetration_check_can_fail():
    door = generate("door_left", 3)
    closed = generate("drawer", 3)
    assert penetrations(door, [0.0]) == [] and penetrations(closed, [0.0]) == []
    # Door hinged the wrong way round swings into the carcass; drawer pushed in hits the back wall.
    door.joint_axis_p = -door.joint_axis_p
    assert penetrations(door, [0.5])
    closed.joint_axis_p = -closed.joint_axis_p
    assert penetrations(closed, [0.05])
    # Without the front gap the door touches the carcass at q = 0.
    squeezed = generate("door_right", 4)
    squeezed.part_pose_o[0] += procedural.GAP
    assert penetrations(squeezed, [0.0])


def test_handle_annotation_on_moving_part(all_objects):
    for o in all_objects:
        assert o.handle_type in procedural.HANDLE_TYPES
        c, h = o.handle_center_p, o.handle_half_extents
        lo, hi = o.moving.visual.bounds
        assert np.all(c - h >= lo - 1e-12) and np.all(c + h <= hi + 1e-12), o.name
        # The annotated grip is one of the moving part's boxes.
        assert any(np.allclose(b.center, c) and np.allclose(b.half_extents, h) for b in o.moving.boxes), o.name
        # In front of the front panel (first box), within its y/z footprint.
        f = o.moving.boxes[0]
        assert c[0] + h[0] < f.center[0] - f.half_extents[0] - 0.02
        assert np.all(np.abs(c[1:] - f.center[1:]) + h[1:] <= f.half_extents[1:] + 1e-12), o.name


# --------------------------------------------------------------------------------------------
# USD
# --------------------------------------------------------------------------------------------


def test_usd_roundtrip_exact(tmp_path):
    from pxr import Usd, UsdGeom, UsdPhysics

    for obj in (generate("door_left", 11), generate("two_doors", 12), generate("drawer_with_door", 13)):
        p = write_object_usd(obj, tmp_path / f"{obj.name}.usda")
        back = read_object_usd(p)
        assert object_digest(back) == object_digest(obj)
        assert back.extra == obj.extra and back.seed == obj.seed
        # A real stage: z up, metres, physics schemas consistent with the object.
        st = Usd.Stage.Open(str(p))
        assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(st) == 1.0
        root = st.GetDefaultPrim()
        assert root.HasAPI(UsdPhysics.ArticulationRootAPI)
        for body in ("base", "part"):
            prim = root.GetChild(body)
            assert prim.HasAPI(UsdPhysics.RigidBodyAPI)
            cubes = [c for c in prim.GetChildren() if c.GetTypeName() == "Cube"]
            assert len(cubes) == len(getattr(obj, "base" if body == "base" else "moving").boxes)
            assert all(c.HasAPI(UsdPhysics.CollisionAPI) for c in cubes)
        jp = root.GetChild("joint")
        if obj.joint_type == "revolute":
            j = UsdPhysics.RevoluteJoint(jp)
            assert j.GetUpperLimitAttr().Get() == pytest.approx(np.degrees(obj.joint_limits[1]), rel=1e-6)
        else:
            j = UsdPhysics.PrismaticJoint(jp)
            assert j.GetUpperLimitAttr().Get() == pytest.approx(obj.joint_limits[1], rel=1e-6)
        assert j.GetAxisAttr().Get() == "X"
        q1 = j.GetLocalRot1Attr().Get()
        R1 = quat_to_matrix([*q1.GetImaginary(), q1.GetReal()])
        assert np.allclose(R1[:, 0], obj.joint_axis_p, atol=1e-6)
        q0 = j.GetLocalRot0Attr().Get()
        R0 = quat_to_matrix([*q0.GetImaginary(), q0.GetReal()])
        assert np.allclose(R0, quat_to_matrix(obj.part_pose_o[3:]) @ R1, atol=1e-6)
        assert np.allclose(j.GetLocalPos0Attr().Get(), obj.part_pose_o[:3], atol=1e-6)
        # The part Xform sits at part_pose_o.
        M = np.array(UsdGeom.Xformable(root.GetChild("part")).ComputeLocalToWorldTransform(0)).T
        assert np.allclose(M[:3, 3], obj.part_pose_o[:3])


def test_usd_roundtrip_meshes_and_none_fields(tmp_path):
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    hull = trimesh.creation.icosphere(1, 0.05)
    obj = ArticulatedObject(
        name="mesh_obj",
        category="door",
        base=Part(meshes=[box], visual=box, density=321.5),
        moving=Part(boxes=[Box((0.1, 0, 0), (0.01, 0.2, 0.3), (0.0, 0.0, 0.3826834323650898, 0.9238795325112867))], meshes=[hull]),
        joint_type="revolute",
        joint_axis_p=np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5]),
        part_pose_o=[0.1, 0.2, 0.3, 0.0, 0.0, 0.3826834323650898, 0.9238795325112867],
        joint_limits=(0.0, 1.2345678901234567),
        source="partnet:123:joint_0",
        extra={"a": [1, 2.5, "x"], "nested": {"q": 1e-17}},
    )
    back = read_object_usd(write_object_usd(obj, tmp_path / "m.usda"))
    assert object_digest(back) == object_digest(obj)
    assert back.seed is None and back.handle_center_p is None and back.moving.visual is None
    assert len(back.base.meshes) == 1 and len(back.moving.meshes) == 1


def test_usd_malformed_inputs(tmp_path):
    good = write_object_usd(generate("door_right", 2), tmp_path / "good.usda")
    text = good.read_text()

    def bad(name, new_text):
        p = tmp_path / name
        p.write_text(new_text)
        return p

    cases = [
        (tmp_path / "missing.usda", FileNotFoundError, "no such USD file"),
        (bad("garbage.usda", "#usda 1.0\ndef Xform ( {{{"), ValueError, "cannot open USD stage"),
        (bad("nopart.usda", text.replace('def Xform "part"', 'def Xform "prat"')), ValueError, "no part prim"),
        (bad("joint.usda", text.replace("PhysicsRevoluteJoint", "PhysicsSphericalJoint")), ValueError, "unknown joint type"),
        (bad("jt.usda", text.replace('joint_type = "revolute"', 'joint_type = "ball"')), ValueError, "unknown joint type 'ball'"),
        (bad("attr.usda", "\n".join(l for l in text.splitlines() if "warp_afford:joint_limits" not in l)), ValueError, "missing attribute warp_afford:joint_limits"),
        (bad("nodefault.usda", text.replace('defaultPrim = "door_right_2"', "")), ValueError, "no default prim"),
    ]
    for path, exc, msg in cases:
        with pytest.raises(exc) as ei:
            read_object_usd(path)
        s = str(ei.value)
        assert msg in s and str(path) in s and "\n" not in s, s
    with pytest.raises(ValueError, match="must end in"):
        write_object_usd(generate("door_right", 2), tmp_path / "x.obj")


# --------------------------------------------------------------------------------------------
# Shipped set
# --------------------------------------------------------------------------------------------


def test_shipped_regeneration_bit_identical(tmp_path):
    manifest = json.loads((ASSETS / "manifest.json").read_text())
    fresh = build_shipped.build(tmp_path)
    assert (tmp_path / "manifest.json").read_bytes() == (ASSETS / "manifest.json").read_bytes()
    n = 0
    for cat, splits in manifest["splits"].items():
        for split, entries in splits.items():
            assert [e["name"] for e in entries] == [e["name"] for e in fresh["splits"][cat][split]]
            for e in entries:
                assert sha256(tmp_path / e["file"]) == e["sha256"] == sha256(ASSETS / e["file"]), e["file"]
                n += 1
            committed = sorted(p.name for p in (ASSETS / cat / split).glob("*.usda"))
            assert committed == sorted(Path(e["file"]).name for e in entries)
    assert n == 116
    assert sum(p.stat().st_size for p in ASSETS.rglob("*")) < 5e6
    # `build_shipped --check`: clean on a fresh build, and names the one file changed by one byte
    assert build_shipped.check(tmp_path) == []
    victim = tmp_path / manifest["splits"]["door"]["test"][3]["file"]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 1
    victim.write_bytes(bytes(data))
    assert build_shipped.check(tmp_path) == [f"{victim}: sha256 differs from a fresh build"]
    victim.unlink()
    assert build_shipped.check(tmp_path) == [f"{victim}: missing"]


def test_shipped_split_sizes_and_identity(shipped_mem):
    sizes = {(c, s): len(v) for (c, s), v in shipped_mem.items()}
    assert sizes == {("door", "train"): 44, ("door", "test"): 12, ("drawer", "train"): 44, ("drawer", "test"): 16}
    for cat in ("door", "drawer"):
        train = {o.name for o in shipped_mem[(cat, "train")]}
        test = {o.name for o in shipped_mem[(cat, "test")]}
        assert not train & test and len(train) == 44
        assert {o.category for o in shipped_mem[(cat, "train")]} == {cat}
    door_variants = [o.variant for o in shipped_mem[("door", "train")]]
    assert {v: door_variants.count(v) for v in set(door_variants)} == {
        "door_left": 11, "door_right": 11, "two_doors_left": 11, "two_doors_right": 11}
    # Files and in-memory generation give identical objects.
    from_files = shipped_split("drawer", "test")
    assert [object_digest(o) for o in from_files] == [object_digest(o) for o in shipped_mem[("drawer", "test")]]
    assert len(shipped_split("door", "test")) == 12
    with pytest.raises(ValueError, match="Unknown split"):
        shipped_split("door", "val")
    with pytest.raises(ValueError, match="Unknown category"):
        shipped_split("chair", "train")


def test_load_objects(tmp_path):
    assert len(load_objects(None, "door")) == 44
    assert len(load_objects(ASSETS / "drawer" / "test")) == 16
    assert len(load_objects(str(ASSETS), category="door")) == 56
    one = sorted((ASSETS / "door" / "test").glob("*.usda"))[0]
    obj = generate("drawer", 1)
    mixed = load_objects([one, obj])
    assert [o.name for o in mixed] == [one.stem, obj.name]
    assert load_objects(obj, "drawer") == [obj]
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_objects(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="needs a category"):
        load_objects(None)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty: directory contains no"):
        load_objects(tmp_path / "empty")
    with pytest.raises(ValueError, match="no door objects"):
        load_objects(ASSETS / "drawer" / "test", "door")
    # An object named explicitly with the wrong category is an error, never silently dropped.
    with pytest.raises(ValueError, match=r"is a drawer, not a door"):
        load_objects([one, obj], "door")
    with pytest.raises(ValueError, match=r"from .*\.usda\) is a door, not a drawer"):
        load_objects(one, "drawer")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(ValueError, match="x.txt: not an object file"):
        load_objects(tmp_path / "x.txt")


# --------------------------------------------------------------------------------------------
# PartNet-Mobility
# --------------------------------------------------------------------------------------------

# The sample, described in the project's object frame (z up, front -x) before scaling; written in
# PartNet-Mobility's raw frame (y up, front +z) via R_YUP_TO_ZUP^T.
_R = partnet.R_YUP_TO_ZUP
BODY = [  # (lo, hi) boxes of the cabinet body
    ((-0.25, -0.4, 0.0), (0.25, 0.4, 0.02)),
    ((-0.25, -0.4, 0.88), (0.25, 0.4, 0.9)),
    ((-0.25, 0.38, 0.02), (0.25, 0.4, 0.88)),
    ((-0.25, -0.4, 0.02), (0.25, -0.38, 0.88)),
    ((0.23, -0.38, 0.02), (0.25, 0.38, 0.88)),
    ((-0.25, -0.38, 0.68), (0.23, 0.38, 0.70)),
]
DOOR = [((-0.27, -0.4, 0.003), (-0.253, 0.4, 0.687))]
DOOR_HANDLE = ((-0.31, -0.36, 0.3), (-0.29, -0.34, 0.45))
DOOR_HANDLE_POST = ((-0.29, -0.355, 0.36), (-0.27, -0.345, 0.39))
HINGE = np.array([-0.253, 0.4, 0.003])
DRAWER = [
    ((-0.27, -0.4, 0.692), (-0.253, 0.4, 0.9)),
    ((-0.253, -0.37, 0.705), (0.2, 0.37, 0.715)),
    ((-0.253, 0.36, 0.715), (0.2, 0.37, 0.85)),
    ((-0.253, -0.37, 0.715), (0.2, -0.36, 0.85)),
    ((0.19, -0.36, 0.715), (0.2, 0.36, 0.85)),
]
DRAWER_HANDLE = ((-0.30, -0.1, 0.785), (-0.27, 0.1, 0.805))
DRAWER_ORIGIN = np.array([-0.253, 0.0, 0.692])


def _raw(v):
    """Object-frame points -> PartNet raw frame."""
    return np.asarray(v, dtype=np.float64) @ _R  # (R^T v) for row vectors


def _write_box_obj(path: Path, lo, hi, to_raw=True):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation(0.5 * (lo + hi))
    if to_raw:
        m = trimesh.Trimesh(_raw(m.vertices), m.faces, process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    m.export(path)


def _xyz(v):
    return " ".join(repr(float(x)) for x in v)


def make_partnet_sample(root: Path, *, standard_base=True, door_handle_name="handle-5") -> Path:
    """A tiny PartNet-Mobility folder: a body, a door (joint_0, limits [-pi/2, 0]: opens with negative
    q) with a handle visual, a drawer (joint_1) with a handle child link (link_3)."""
    d = root / "7001"
    objs = d / "textured_objs"
    files = {}
    k = 0
    for group, boxes in (("body", BODY), ("door", DOOR + [DOOR_HANDLE, DOOR_HANDLE_POST]), ("drawer", DRAWER), ("dhandle", [DRAWER_HANDLE])):
        files[group] = []
        for lo, hi in boxes:
            k += 1
            _write_box_obj(objs / f"original-{k}.obj", lo, hi)
            files[group].append(f"textured_objs/original-{k}.obj")
    hinge_raw, drawer_raw = _raw(HINGE), _raw(DRAWER_ORIGIN)

    def link(name, fns, origin_raw=(0.0, 0.0, 0.0), names=None):
        names = names or [f"{name}-{i}" for i in range(len(fns))]
        o = _xyz(-np.asarray(origin_raw))
        vis = "".join(f'<visual name="{n}"><origin xyz="{o}"/><geometry><mesh filename="{f}"/></geometry></visual>' for n, f in zip(names, fns))
        col = "".join(f'<collision><origin xyz="{o}"/><geometry><mesh filename="{f}"/></geometry></collision>' for f in fns)
        return f'<link name="{name}">{vis}{col}</link>\n'

    door_names = ["door_frame-1", door_handle_name, door_handle_name]
    urdf = '<?xml version="1.0"?>\n<robot name="partnet_sample">\n'
    urdf += '<link name="base"/>\n' if standard_base else ""
    urdf += link("link_0", files["door"], hinge_raw, door_names)
    urdf += link("link_1", files["drawer"], drawer_raw)
    urdf += link("link_2", files["body"])
    urdf += link("link_3", files["dhandle"], drawer_raw)
    urdf += (
        f'<joint name="joint_0" type="revolute"><origin xyz="{_xyz(hinge_raw)}"/><axis xyz="0 1 0"/>'
        '<parent link="link_2"/><child link="link_0"/><limit lower="-1.5707963" upper="0.0"/></joint>\n'
        f'<joint name="joint_1" type="prismatic"><origin xyz="{_xyz(drawer_raw)}"/><axis xyz="0 0 1"/>'
        '<parent link="link_2"/><child link="link_1"/><limit lower="0" upper="0.35"/></joint>\n'
        '<joint name="joint_3" type="fixed"><parent link="link_1"/><child link="link_3"/></joint>\n'
    )
    if standard_base:
        urdf += '<joint name="joint_2" type="fixed"><origin rpy="1.570796326794897 0 -1.570796326794897" xyz="0 0 0"/><parent link="base"/><child link="link_2"/></joint>\n'
    urdf += "</robot>\n"
    (d / "mobility.urdf").write_text(urdf)
    (d / "semantics.txt").write_text("link_0 hinge door\nlink_1 slider drawer\nlink_2 heavy cabinet_frame\nlink_3 static handle\n")
    return d


def _expected_offset(scale):
    lo = np.min([b[0] for b in BODY + DOOR + DRAWER + [DOOR_HANDLE, DRAWER_HANDLE]], axis=0)
    hi = np.max([b[1] for b in BODY + DOOR + DRAWER + [DOOR_HANDLE, DRAWER_HANDLE]], axis=0)
    return -scale * np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])


def _to_part(obj, p_obj):
    T = obj.part_pose_at(0.0)
    return np.linalg.solve(T, np.r_[p_obj, 1.0])[:3]


def test_partnet_sample(tmp_path):
    folder = make_partnet_sample(tmp_path)
    objs = partnet.load_partnet(folder)
    assert [o.name for o in objs] == ["partnet_7001_joint_0", "partnet_7001_joint_1"]
    door, drawer = objs
    s = 0.7
    off = _expected_offset(s)
    # Scale and frame: bottom centre origin, 0.7 x the sample's size.
    for o in objs:
        lo, hi = trimesh.util.concatenate([o.base.visual, o.moving.visual.copy().apply_transform(o.part_pose_at(0.0))]).bounds
        assert np.allclose(hi - lo, s * np.array([0.31 + 0.25, 0.8, 0.9]), atol=1e-9)
        assert np.allclose([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]], 0.0, atol=1e-9)
        assert o.source.startswith("partnet:7001:") and o.extra["scale"] == s and o.extra["y_up"] is False
    # Door: hinge on its +y edge, opens with +q towards -x although the URDF opens with negative q.
    assert door.category == "door" and door.joint_type == "revolute" and door.variant == "door_left"
    assert door.joint_limits == pytest.approx((0.0, 1.5707963))
    assert np.allclose(door.part_pose_o[:3], s * HINGE + off)
    assert np.allclose(quat_to_matrix(door.part_pose_o[3:]) @ door.joint_axis_p, [0, 0, -1])
    assert door.extra["open_sign"] == -1.0
    c_obj = s * np.array([0.5 * (-0.31 - 0.27), -0.35, 0.375]) + off
    assert np.allclose(door.handle_center_p, _to_part(door, c_obj), atol=1e-9)
    assert door.handle_type == "bar"
    # Drawer: prismatic towards -x, range scaled, handle from the child link labelled 'handle'.
    assert drawer.category == "drawer" and drawer.variant == "drawer_with_door"
    assert drawer.joint_limits == pytest.approx((0.0, 0.35 * s))
    assert np.allclose(quat_to_matrix(drawer.part_pose_o[3:]) @ drawer.joint_axis_p, [-1, 0, 0])
    assert np.allclose(drawer.part_pose_o[:3], s * DRAWER_ORIGIN + off)
    hc = s * 0.5 * (np.array(DRAWER_HANDLE[0]) + np.array(DRAWER_HANDLE[1])) + off
    assert np.allclose(drawer.handle_center_p, _to_part(drawer, hc), atol=1e-9)
    assert np.allclose(drawer.handle_half_extents, np.abs(quat_to_matrix(drawer.part_pose_o[3:]).T @ (s * 0.5 * (np.array(DRAWER_HANDLE[1]) - DRAWER_HANDLE[0]))), atol=1e-9)
    # Other joints frozen into the base: the door object's base holds the drawer and vice versa.
    assert door.extra["frozen_joints"] == {"joint_1": 0.0} and drawer.extra["frozen_joints"] == {"joint_0": 0.0}
    # Convex pieces: every box stays one convex piece; visual meshes kept.
    assert len(door.base.meshes) == 6 + 6 and len(door.moving.meshes) == 3
    assert len(drawer.base.meshes) == 6 + 3 and len(drawer.moving.meshes) == 6
    for o in objs:
        for m in o.base.meshes + o.moving.meshes:
            assert m.is_watertight and m.volume == pytest.approx(m.convex_hull.volume)
        assert len(o.moving.visual.faces) == 12 * len(o.moving.meshes)
    # The drawer's geometry sits where the sample put it (frame consistency of the part geometry).
    lo, hi = drawer.moving.visual.copy().apply_transform(drawer.part_pose_at(0.0)).bounds
    assert np.allclose(lo, s * np.array([-0.30, -0.4, 0.692]) + off) and np.allclose(hi, s * np.array([0.2, 0.4, 0.9]) + off)
    # The same object without the standard y-up -> z-up root joint (raw y-up URDF) loads identically.
    raw = partnet.load_partnet(make_partnet_sample(tmp_path / "raw", standard_base=False))
    assert raw[0].extra["y_up"] is True
    for a, b in zip(objs, raw):
        assert np.allclose(a.part_pose_o, b.part_pose_o) and np.allclose(a.handle_center_p, b.handle_center_p)
        assert np.allclose(a.base.visual.vertices, b.base.visual.vertices)
    # Filters, USD round trip and load_objects on the folder.
    assert [o.name for o in partnet.load_partnet(folder, category="drawer")] == ["partnet_7001_joint_1"]
    assert [o.name for o in partnet.load_partnet(folder, joint="joint_0", scale=1.0)] == ["partnet_7001_joint_0"]
    back = read_object_usd(write_object_usd(drawer, tmp_path / "drawer.usda"))
    assert object_digest(back) == object_digest(drawer)
    assert [o.name for o in load_objects(tmp_path, category="door")] == ["partnet_7001_joint_0"] * 2
    assert len(load_objects(folder / "mobility.urdf")) == 2


def test_convex_decompose_nonconvex():
    # A watertight L-shaped prism (non-convex) is split by CoACD; the cap is respected.
    P = np.array([(0, 0), (0.4, 0), (0.4, 0.02), (0.02, 0.02), (0.02, 0.3), (0, 0.3)], dtype=float)
    P = np.roll(P, -3, axis=0)  # fan triangulation from the reflex vertex
    n = len(P)
    V = np.vstack([np.c_[P, np.zeros(n)], np.c_[P, np.full(n, 0.5)]])
    F = [[0, i + 1, i] for i in range(1, n - 1)] + [[n, n + i, n + i + 1] for i in range(1, n - 1)]
    F += [f for i in range(n) for f in ([i, (i + 1) % n, n + (i + 1) % n], [i, n + (i + 1) % n, n + i])]
    L = trimesh.Trimesh(V, F)
    L.fix_normals()
    assert L.is_watertight and L.volume / L.convex_hull.volume < 0.5
    pieces = partnet.convex_decompose(L, max_pieces=8)
    assert 2 <= len(pieces) <= 8
    assert sum(p.volume for p in pieces) < 0.5 * L.convex_hull.volume  # the notch stays open
    lo, hi = trimesh.util.concatenate(pieces).bounds
    assert np.allclose(lo, L.bounds[0], atol=0.01) and np.allclose(hi, L.bounds[1], atol=0.01)
    assert len(partnet.convex_decompose(L, max_pieces=1)) == 1
    # Already-convex components are kept as their hulls (no CoACD).
    boxes = trimesh.util.concatenate([trimesh.creation.box((0.1, 0.1, 0.1)), trimesh.creation.box((0.1, 0.1, 0.1)).apply_translation((1, 0, 0))])
    assert len(partnet.convex_decompose(boxes, max_pieces=4)) == 2


def test_partnet_malformed_inputs(tmp_path):
    folder = make_partnet_sample(tmp_path)
    urdf = folder / "mobility.urdf"
    text = urdf.read_text()

    def expect(exc, msg, must_name):
        with pytest.raises(exc) as ei:
            partnet.load_partnet(folder)
        s = str(ei.value)
        assert msg in s and str(must_name) in s and "\n" not in s, s

    (folder / "textured_objs" / "original-3.obj").rename(folder / "textured_objs" / "gone.obj")
    expect(FileNotFoundError, "references missing mesh file", "original-3.obj")
    (folder / "textured_objs" / "gone.obj").rename(folder / "textured_objs" / "original-3.obj")
    urdf.write_text(text.replace("</robot>", ""))
    expect(ValueError, "malformed URDF XML", urdf)
    urdf.write_text(text.replace('type="prismatic"', 'type="planar"'))
    expect(ValueError, "unknown joint type 'planar'", urdf)
    urdf.write_text(text.replace('<child link="link_3"/>', '<child link="link_9"/>'))
    expect(ValueError, "unknown link 'link_9'", urdf)
    urdf.write_text(text)
    (folder / "semantics.txt").write_text("link_0 hinge\n")
    expect(ValueError, "expected 'link_name joint_type label'", folder / "semantics.txt")
    (folder / "semantics.txt").unlink()
    expect(FileNotFoundError, "no such semantics file", folder / "semantics.txt")
    urdf.unlink()
    expect(FileNotFoundError, "no mobility.urdf", folder)
    with pytest.raises(FileNotFoundError, match="no such PartNet-Mobility folder"):
        partnet.load_partnet(tmp_path / "none")
    folder2 = make_partnet_sample(tmp_path / "b")
    with pytest.raises(ValueError, match="no joint named 'joint_7'"):
        partnet.load_partnet(folder2, joint="joint_7")
    (folder2 / "textured_objs" / "original-1.obj").write_text("this is not an obj file\n")
    with pytest.raises(ValueError, match="original-1.obj"):
        partnet.load_partnet(folder2)


def test_mesh_objects_of_any_piece_counts_share_a_scene(tmp_path):
    """Newton 1.8 hands MuJoCo Warp per-world mesh data (each world simulates its own convex pieces);
    objects with fewer pieces are padded with tiny hidden hulls (copies: the objects are unchanged);
    box and mesh objects together are an error naming the object."""
    import warp as wp

    from warp_afford.scene import SceneCfg, build_scene

    folder = make_partnet_sample(tmp_path)
    small = partnet.load_partnet(folder, category="door", scale=0.7)[0]
    big = partnet.load_partnet(folder, category="door", scale=1.0)[0]
    big.name = "big"
    sc = build_scene([small, big], 2, wp.get_device("cpu"), SceneCfg())
    m = sc.solver.mjw_model
    dataid, rbound = m.geom_dataid.numpy(), m.geom_rbound.numpy()
    assert dataid.shape[0] == 2 and not np.array_equal(dataid[0], dataid[1])  # world 1 has its own meshes
    assert not np.allclose(rbound[0], rbound[1])
    fewer = partnet.load_partnet(folder, category="door", scale=1.0)[0]
    fewer.name = "fewer"
    fewer.moving.meshes = fewer.moving.meshes[:-1]
    sc = build_scene([small, fewer], 2, wp.get_device("cpu"), SceneCfg())
    assert len(fewer.moving.meshes) == 2  # the given object is unchanged; the scene's copy is padded
    padded = sc.objects[1].moving.meshes
    assert len(padded) == 3 and padded[2].volume < 1e-8 and padded[2].is_watertight
    hull = trimesh.Trimesh(fewer.moving.meshes[0].vertices).convex_hull
    assert hull.contains(padded[2].vertices).all()  # hidden inside the first piece
    assert sc.solver.mjw_model.geom_dataid.numpy().shape[0] == 2
    from warp_afford import make_env
    from warp_afford.assets.spec import pad_meshes

    env = make_env("open_door", 2, device="cpu", objects=[small, fewer], cloud__num_points=64, cloud__num_surface=256)
    for _ in range(3):
        obs, rew, _, _ = env.step(torch.rand(2, env.num_actions) * 2 - 1)
    assert torch.isfinite(rew).all() and int(env.num_nonfinite_resets) == 0 and int(env.num_overflow_resets) == 0

    with pytest.raises(ValueError, match="more than the 1 slots"):
        pad_meshes(fewer.moving, 1)
    box_door = generate("door_left", 0)
    with pytest.raises(ValueError, match=r"convex meshes but .*box \(procedural\) and mesh \(PartNet\) objects cannot"):
        build_scene([small, box_door], 2, wp.get_device("cpu"), SceneCfg())


def test_make_env_takes_the_task_category_of_a_partnet_cabinet(tmp_path):
    """A PartNet-Mobility cabinet with a door and a drawer: a door task gets its door joint and a
    drawer task its drawer joint (make_env and run.py --objects pass the task's category)."""
    from warp_afford import make_env

    folder = make_partnet_sample(tmp_path / "7001")
    door = make_env("open_door", 1, device="cpu", objects=folder, cloud__num_points=64, cloud__num_surface=256)
    assert [o.name for o in door.scene.objects] == ["partnet_7001_joint_0"]
    drawer = make_env("pull_drawer", 1, device="cpu", objects=[folder], cloud__num_points=64, cloud__num_surface=256)
    assert [o.name for o in drawer.scene.objects] == ["partnet_7001_joint_1"]


def test_partnet_joint_without_range_is_skipped_with_a_warning(tmp_path):
    folder = make_partnet_sample(tmp_path / "7001")
    urdf = folder / "mobility.urdf"
    urdf.write_text(urdf.read_text().replace('<limit lower="0" upper="0.35"/>', '<limit lower="0" upper="0"/>'))
    with pytest.warns(UserWarning, match=r"joint 'joint_1' has no range to open \(limits 0.0, 0.0\): skipped"):
        objs = partnet.load_partnet(folder)
    assert [o.name for o in objs] == ["partnet_7001_joint_0"]
    with pytest.raises(ValueError, match="joint 'joint_1' has no range to open"):
        partnet.load_partnet(folder, joint="joint_1")
