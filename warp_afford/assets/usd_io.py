"""ArticulatedObject <-> USD (``.usda`` text preferred), exact round trip.

Stage layout (z up, metersPerUnit 1, kilogramsPerUnit 1), default prim ``/<name>``:

    /<name>                Xform, PhysicsArticulationRootAPI, warp_afford:* object annotations
        base               Xform (identity = object frame), PhysicsRigidBodyAPI + MassAPI
            box_000 ...    Cube (size 2; xformOp translate/orient/scale(= half extents), all double),
                           PhysicsCollisionAPI
            mesh_000 ...   Mesh, convex collision piece: PhysicsCollisionAPI + MeshCollisionAPI(convexHull)
            visual         Mesh, surface for point sampling (no collision)
        part               Xform at part_pose_o (translate double3 + orient quatd), RigidBodyAPI + MassAPI
            ...            same children, in the part frame
        root_joint         PhysicsFixedJoint world -> base (fixed-base articulation)
        joint              PhysicsRevoluteJoint / PhysicsPrismaticJoint base -> part, axis "X" of a
                           joint frame whose x axis is ``joint_axis_p``: localPos0/localRot0 = that
                           frame in the base (object) frame at q = 0, localPos1 = 0, localRot1 = its
                           rotation in the part frame; limits in degrees (revolute) or metres.

Collision prims get purpose ``guide`` when the body has a visual mesh (so viewers draw the visual,
as Newton's importer does). The physics schema values (float) are for viewers and other tools; the
exact values are the float64 ``warp_afford:*`` custom attributes, which ``read_object_usd`` uses:
object prim: name, category, variant, source, seed (absent = None), joint_type, joint_axis_p,
part_pose_o, joint_limits, handle_center_p / handle_half_extents (absent = None), handle_type,
extra_json, format_version; body prims: density; mesh prims: role ('collision' | 'visual'),
points64 (double3[], the exact vertices). Writing is deterministic (shortest round-trip float text,
no timestamps), so regenerating a file gives identical bytes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .spec import JOINT_TYPES, ArticulatedObject, Box, Part, quat_to_matrix

NS = "warp_afford"
FORMAT_VERSION = 1
_JOINT_PRIM_TYPES = {"revolute": "PhysicsRevoluteJoint", "prismatic": "PhysicsPrismaticJoint"}
_COLORS = {"base": (0.45, 0.55, 0.75), "part": (0.9, 0.6, 0.3)}


def _pxr():
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, Vt

    return Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, Vt


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def write_object_usd(obj: ArticulatedObject, path) -> Path:
    """Write ``obj`` to ``path`` (``.usda`` text, or ``.usd``/``.usdc`` crate); returns the path."""
    Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    path = Path(path)
    if path.suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"{path}: USD file name must end in .usda, .usd or .usdc")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)

    root_path = Sdf.Path("/" + Tf.MakeValidIdentifier(obj.name))
    root = UsdGeom.Xform.Define(stage, root_path).GetPrim()
    stage.SetDefaultPrim(root)
    UsdPhysics.ArticulationRootAPI.Apply(root)
    T = Sdf.ValueTypeNames
    _attr(root, "format_version", T.Int, FORMAT_VERSION)
    _attr(root, "name", T.String, obj.name)
    _attr(root, "category", T.String, obj.category)
    _attr(root, "variant", T.String, obj.variant)
    _attr(root, "source", T.String, obj.source)
    if obj.seed is not None:
        _attr(root, "seed", T.Int64, int(obj.seed))
    _attr(root, "joint_type", T.String, obj.joint_type)
    _attr(root, "joint_axis_p", T.Double3, Gf.Vec3d(*obj.joint_axis_p.tolist()))
    _attr(root, "part_pose_o", T.DoubleArray, Vt.DoubleArray(obj.part_pose_o.tolist()))
    _attr(root, "joint_limits", T.Double2, Gf.Vec2d(*obj.joint_limits))
    if obj.handle_center_p is not None:
        _attr(root, "handle_center_p", T.Double3, Gf.Vec3d(*obj.handle_center_p.tolist()))
    if obj.handle_half_extents is not None:
        _attr(root, "handle_half_extents", T.Double3, Gf.Vec3d(*obj.handle_half_extents.tolist()))
    _attr(root, "handle_type", T.String, obj.handle_type)
    _attr(root, "extra_json", T.String, json.dumps(obj.extra, sort_keys=True))

    base_path, part_path = root_path.AppendChild("base"), root_path.AppendChild("part")
    _write_body(stage, base_path, obj.base, None, "base")
    _write_body(stage, part_path, obj.moving, obj.part_pose_o, "part")

    fixed = UsdPhysics.FixedJoint.Define(stage, root_path.AppendChild("root_joint"))
    fixed.CreateBody1Rel().SetTargets([base_path])

    R_axis = _frame_with_x_along(obj.joint_axis_p)  # joint frame in the part frame
    R0 = quat_to_matrix(obj.part_pose_o[3:]) @ R_axis  # joint frame in the base frame
    jpath = root_path.AppendChild("joint")
    if obj.joint_type == "revolute":
        joint = UsdPhysics.RevoluteJoint.Define(stage, jpath)
        lo, hi = np.degrees(obj.joint_limits[0]), np.degrees(obj.joint_limits[1])
    else:
        joint = UsdPhysics.PrismaticJoint.Define(stage, jpath)
        lo, hi = obj.joint_limits
    joint.CreateBody0Rel().SetTargets([base_path])
    joint.CreateBody1Rel().SetTargets([part_path])
    joint.CreateAxisAttr(UsdPhysics.Tokens.x)
    joint.CreateLocalPos0Attr(Gf.Vec3f(*obj.part_pose_o[:3].tolist()))
    joint.CreateLocalRot0Attr(_quatf(R0))
    joint.CreateLocalPos1Attr(Gf.Vec3f(0.0, 0.0, 0.0))
    joint.CreateLocalRot1Attr(_quatf(R_axis))
    joint.CreateLowerLimitAttr(float(lo))
    joint.CreateUpperLimitAttr(float(hi))

    path.parent.mkdir(parents=True, exist_ok=True)
    if not stage.GetRootLayer().Export(str(path)):
        raise ValueError(f"{path}: USD export failed")
    return path


def _attr(prim, name, type_name, value):
    a = prim.CreateAttribute(f"{NS}:{name}", type_name, custom=True)
    a.Set(value)
    return a


def _frame_with_x_along(axis) -> np.ndarray:
    """float64 [3, 3] rotation whose first column is the unit vector ``axis`` (minimal rotation from +x)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    x = np.array([1.0, 0.0, 0.0])
    c = float(x @ a)
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([-1.0, -1.0, 1.0])  # 180 deg about z
    v = np.cross(x, a)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def _quatf(R):
    from pxr import Gf

    from .spec import matrix_to_quat

    x, y, z, w = matrix_to_quat(R).tolist()
    return Gf.Quatf(w, Gf.Vec3f(x, y, z))


def _write_body(stage, path, part: Part, pose7, kind: str):
    Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    xf = UsdGeom.Xform.Define(stage, path)
    prim = xf.GetPrim()
    if pose7 is not None:
        xf.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*pose7[:3].tolist()))
        x, y, z, w = pose7[3:].tolist()
        xf.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(w, Gf.Vec3d(x, y, z)))
    UsdPhysics.RigidBodyAPI.Apply(prim)
    UsdPhysics.MassAPI.Apply(prim).CreateDensityAttr(float(part.density))
    _attr(prim, "density", Sdf.ValueTypeNames.Double, float(part.density))
    purpose = UsdGeom.Tokens.guide if part.visual is not None else UsdGeom.Tokens.default_
    for i, b in enumerate(part.boxes):
        cube = UsdGeom.Cube.Define(stage, path.AppendChild(f"box_{i:03d}"))
        cube.CreateSizeAttr(2.0)
        cube.CreatePurposeAttr(purpose)
        cube.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*b.center.tolist()))
        x, y, z, w = b.quat_xyzw.tolist()
        cube.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(w, Gf.Vec3d(x, y, z)))
        cube.AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*b.half_extents.tolist()))
        UsdPhysics.CollisionAPI.Apply(cube.GetPrim())
    for i, m in enumerate(part.meshes):
        mesh = _write_mesh(stage, path.AppendChild(f"mesh_{i:03d}"), m, "collision")
        mesh.CreatePurposeAttr(purpose)
        UsdPhysics.CollisionAPI.Apply(mesh.GetPrim())
        UsdPhysics.MeshCollisionAPI.Apply(mesh.GetPrim()).CreateApproximationAttr(UsdPhysics.Tokens.convexHull)
    if part.visual is not None:
        mesh = _write_mesh(stage, path.AppendChild("visual"), part.visual, "visual")
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*_COLORS[kind])]))


def _write_mesh(stage, path, m, role: str):
    Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    v = np.ascontiguousarray(np.asarray(m.vertices, dtype=np.float64))
    f = np.ascontiguousarray(np.asarray(m.faces, dtype=np.int32))
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if len(v):
        lo, hi = v.min(axis=0).astype(np.float32), v.max(axis=0).astype(np.float32)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]))
    _attr(mesh.GetPrim(), "role", Sdf.ValueTypeNames.String, role)
    _attr(mesh.GetPrim(), "points64", Sdf.ValueTypeNames.Double3Array, Vt.Vec3dArray.FromNumpy(v))
    return mesh


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def read_object_usd(path) -> ArticulatedObject:
    """Read an object written by ``write_object_usd``. Raises ``FileNotFoundError`` for a missing file
    and a one-line ``ValueError`` naming the file and the problem for malformed content."""
    Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such USD file")
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Tf.ErrorException as e:
        first = str(e).strip().splitlines()
        raise ValueError(f"{path}: cannot open USD stage: {first[-1].strip() if first else 'parse error'}") from None
    if stage is None:
        raise ValueError(f"{path}: cannot open USD stage")
    root = stage.GetDefaultPrim()
    if not root or not root.IsValid():
        raise ValueError(f"{path}: no default prim (expected the object's root Xform)")
    children = {}
    for name in ("base", "part", "joint"):
        c = root.GetChild(name)
        if not c or not c.IsValid():
            what = {"base": "no base prim", "part": "no part prim", "joint": "no joint prim"}[name]
            raise ValueError(f"{path}: {what} {str(root.GetPath())}/{name}")
        children[name] = c

    def get(prim, name, required=True):
        a = prim.GetAttribute(f"{NS}:{name}")
        if not a or not a.HasAuthoredValue():
            if required:
                raise ValueError(f"{path}: prim {prim.GetPath()} is missing attribute {NS}:{name}")
            return None
        return a.Get()

    version = get(root, "format_version")
    if int(version) > FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {version} is newer than supported {FORMAT_VERSION}")
    joint_type = str(get(root, "joint_type"))
    if joint_type not in JOINT_TYPES:
        raise ValueError(f"{path}: unknown joint type {joint_type!r}; expected one of {JOINT_TYPES}")
    jprim = children["joint"]
    if jprim.GetTypeName() != _JOINT_PRIM_TYPES[joint_type]:
        raise ValueError(
            f"{path}: unknown joint type {jprim.GetTypeName()!r} at {jprim.GetPath()}; "
            f"expected {_JOINT_PRIM_TYPES[joint_type]} for joint_type {joint_type!r}"
        )
    part_pose = np.array(get(root, "part_pose_o"), dtype=np.float64)
    if part_pose.shape != (7,):
        raise ValueError(f"{path}: {NS}:part_pose_o must have 7 values, got {part_pose.size}")
    hc, hh = get(root, "handle_center_p", False), get(root, "handle_half_extents", False)
    seed = get(root, "seed", False)
    extra_json = get(root, "extra_json")
    try:
        extra = json.loads(extra_json)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: {NS}:extra_json is not valid JSON ({e.msg})") from None
    axis = np.array(get(root, "joint_axis_p"), dtype=np.float64)
    try:
        obj = ArticulatedObject(
            name=str(get(root, "name")),
            category=str(get(root, "category")),
            base=_read_body(path, children["base"], get),
            moving=_read_body(path, children["part"], get),
            joint_type=joint_type,
            joint_axis_p=axis,
            part_pose_o=part_pose,
            joint_limits=tuple(float(x) for x in get(root, "joint_limits")),
            handle_center_p=None if hc is None else np.array(hc, dtype=np.float64),
            handle_half_extents=None if hh is None else np.array(hh, dtype=np.float64),
            handle_type=str(get(root, "handle_type")),
            variant=str(get(root, "variant")),
            source=str(get(root, "source")),
            seed=None if seed is None else int(seed),
            extra=extra,
        )
    except ValueError as e:
        if str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: {e}") from None
    obj.joint_axis_p = axis  # exact stored value (the constructor re-normalises, which may change the last bit)
    return obj


def _read_body(path: Path, prim, get) -> Part:
    part = Part(density=float(get(prim, "density")))
    for c in prim.GetChildren():
        tn = c.GetTypeName()
        if tn == "Cube":
            part.boxes.append(_read_cube(path, c))
        elif tn == "Mesh":
            role = get(c, "role")
            m = _read_mesh(path, c, get)
            if role == "visual":
                part.visual = m
            elif role == "collision":
                part.meshes.append(m)
            else:
                raise ValueError(f"{path}: mesh {c.GetPath()} has unknown {NS}:role {role!r}")
    return part


def _read_cube(path: Path, prim) -> Box:
    size = prim.GetAttribute("size").Get()
    ops = {}
    for name in ("xformOp:translate", "xformOp:orient", "xformOp:scale"):
        a = prim.GetAttribute(name)
        if not a or not a.HasAuthoredValue():
            raise ValueError(f"{path}: cube {prim.GetPath()} is missing attribute {name}")
        ops[name] = a.Get()
    q = ops["xformOp:orient"]
    im = q.GetImaginary()
    half = np.array(ops["xformOp:scale"], dtype=np.float64) * (0.5 * float(2.0 if size is None else size))
    return Box(
        center=np.array(ops["xformOp:translate"], dtype=np.float64),
        half_extents=half,
        quat_xyzw=np.array([im[0], im[1], im[2], q.GetReal()], dtype=np.float64),
    )


def _read_mesh(path: Path, prim, get):
    import trimesh

    pts = get(prim, "points64", required=False)
    if pts is None:
        pts = prim.GetAttribute("points").Get()
    if pts is None:
        raise ValueError(f"{path}: mesh {prim.GetPath()} is missing attribute points")
    v = np.array(pts, dtype=np.float64).reshape(-1, 3)
    counts = prim.GetAttribute("faceVertexCounts").Get()
    idx = prim.GetAttribute("faceVertexIndices").Get()
    if counts is None or idx is None:
        raise ValueError(f"{path}: mesh {prim.GetPath()} is missing faceVertexCounts/faceVertexIndices")
    counts, idx = np.asarray(counts, dtype=np.int64), np.asarray(idx, dtype=np.int64)
    if counts.sum() != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= len(v))):
        raise ValueError(f"{path}: mesh {prim.GetPath()} has inconsistent face indices")
    if np.all(counts == 3):
        faces = idx.reshape(-1, 3)
    else:  # fan-triangulate polygons
        faces, k = [], 0
        for n in counts:
            faces += [[idx[k], idx[k + j], idx[k + j + 1]] for j in range(1, n - 1)]
            k += n
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return trimesh.Trimesh(vertices=v, faces=faces, process=False)
