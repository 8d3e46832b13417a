"""Articulated-object description shared by the generators, loaders, USD I/O and the scene builder.

Conventions (every object, every source):

- Object frame ``o``: z up, origin at the centre of the object's bounding-box *bottom* face, so an
  object placed at ``p_world = (x, y, 0)`` rests on the ground. The *front* (where the handle is, the
  side the robot works from) faces **-x**.
- One fixed base body and one moving part on one joint (the task's joint): the topology every
  world of a SolverMuJoCo scene shares. Every other joint of a source asset is frozen into the base.
- Part frame ``p``: the moving part's body frame. At joint value ``q = 0`` the part frame is at
  ``part_pose_o`` in the object frame. Positive ``q`` always *opens* (door swings towards -x, drawer
  slides towards -x); ``q = 0`` is closed; ``joint_limits = (0, upper)``.
- The joint axis is given in the part frame (``joint_axis_p``, unit length) and passes through the
  part-frame origin (the hinge line for revolute joints).
- Geometry: collision boxes (``Box``: centre, half extents, orientation in the body frame) and/or
  convex collision meshes (``trimesh.Trimesh``, vertices in the body frame). ``visual`` is the
  surface mesh in the body frame used for point sampling and ray casting; when absent it is the
  union of the boxes and convex meshes.
- Units: metres, radians, kilograms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

JOINT_TYPES = ("revolute", "prismatic")


@dataclass
class Box:
    """An oriented box in a body frame."""

    center: np.ndarray
    """float64 [3]: box centre in the body frame [m]."""
    half_extents: np.ndarray
    """float64 [3]: half side lengths along the box's own axes [m]."""
    quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    """float64 [4]: box orientation in the body frame (x, y, z, w)."""

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        self.half_extents = np.asarray(self.half_extents, dtype=np.float64).reshape(3)
        self.quat_xyzw = np.asarray(self.quat_xyzw, dtype=np.float64).reshape(4)
        if np.any(self.half_extents <= 0.0):
            raise ValueError(f"Box half extents must be positive, got {self.half_extents.tolist()}")


@dataclass
class Part:
    """A rigid body's geometry, all in the body's own frame."""

    boxes: list[Box] = field(default_factory=list)
    """Collision boxes (body frame)."""
    meshes: list = field(default_factory=list)
    """Convex collision meshes (``trimesh.Trimesh``, vertices in the body frame)."""
    visual: object | None = None
    """Surface mesh (``trimesh.Trimesh``, body frame) for point sampling and ray casting, or None."""
    density: float = 500.0
    """Density of the collision geometry [kg/m^3]."""

    def surface_mesh(self):
        """The visual mesh, or the union of the collision boxes and meshes (body frame)."""
        import trimesh

        if self.visual is not None:
            return self.visual
        pieces = []
        for b in self.boxes:
            m = trimesh.creation.box(extents=2.0 * b.half_extents)
            T = np.eye(4)
            T[:3, :3] = quat_to_matrix(b.quat_xyzw)
            T[:3, 3] = b.center
            m.apply_transform(T)
            pieces.append(m)
        pieces.extend(self.meshes)
        if not pieces:
            raise ValueError("Part has no geometry: no boxes, no meshes and no visual mesh")
        return trimesh.util.concatenate(pieces)


@dataclass
class ArticulatedObject:
    """One object of a task: a fixed base plus one moving part on one joint."""

    name: str
    """Unique name (used as file name and in logs)."""
    category: str
    """Family: 'door', 'drawer' (later: 'stapler', 'pot', 'chair', 'pick', ...)."""
    base: Part
    """Fixed base geometry in the object frame."""
    moving: Part
    """Moving part geometry in the part frame."""
    joint_type: str
    """'revolute' or 'prismatic'."""
    joint_axis_p: np.ndarray
    """float64 [3]: unit joint axis in the part frame; positive q opens."""
    part_pose_o: np.ndarray
    """float64 [7]: part frame in the object frame at q = 0, (px, py, pz, qx, qy, qz, qw)."""
    joint_limits: tuple[float, float]
    """(lower, upper) [rad or m]; lower is 0 (closed)."""
    handle_center_p: np.ndarray | None = None
    """float64 [3]: handle grasp centre in the part frame, or None if the part has no handle."""
    handle_half_extents: np.ndarray | None = None
    """float64 [3]: half extents of the handle's bounding box (part frame axes)."""
    handle_type: str = "none"
    """'bar', 'loop', 'knob', 'none', ... (annotation)."""
    variant: str = ""
    """Family variant, e.g. 'door_left', 'door_right', 'two_doors_left', 'drawer', 'drawer_with_door'."""
    source: str = "procedural"
    """'procedural', 'partnet:<id>:<joint>', 'usd:<path>'."""
    seed: int | None = None
    """Generator seed, for procedural objects."""
    extra: dict = field(default_factory=dict)
    """Free-form annotations (JSON-serialisable)."""

    def __post_init__(self):
        if self.joint_type not in JOINT_TYPES:
            raise ValueError(f"Unknown joint type {self.joint_type!r} for object {self.name!r}; expected one of {JOINT_TYPES}")
        self.joint_axis_p = np.asarray(self.joint_axis_p, dtype=np.float64).reshape(3)
        n = np.linalg.norm(self.joint_axis_p)
        if n < 1e-9:
            raise ValueError(f"Object {self.name!r} has a zero joint axis")
        self.joint_axis_p = self.joint_axis_p / n
        self.part_pose_o = np.asarray(self.part_pose_o, dtype=np.float64).reshape(7)
        lo, hi = float(self.joint_limits[0]), float(self.joint_limits[1])
        if not hi > lo:
            raise ValueError(f"Object {self.name!r} has joint limits {self.joint_limits}: upper must exceed lower")
        self.joint_limits = (lo, hi)
        if self.handle_center_p is not None:
            self.handle_center_p = np.asarray(self.handle_center_p, dtype=np.float64).reshape(3)
        if self.handle_half_extents is not None:
            self.handle_half_extents = np.asarray(self.handle_half_extents, dtype=np.float64).reshape(3)

    @property
    def family(self) -> str:
        """The object's family for per-family results: its variant, else its category."""
        return self.variant or self.category

    @property
    def uses_meshes(self) -> bool:
        return bool(self.base.meshes or self.moving.meshes)

    def part_pose_at(self, q: float) -> np.ndarray:
        """Part frame in the object frame at joint value q: 4x4 homogeneous matrix."""
        T0 = pose_to_matrix(self.part_pose_o)
        J = np.eye(4)
        if self.joint_type == "revolute":
            J[:3, :3] = axis_angle_to_matrix(self.joint_axis_p, q)
        else:
            J[:3, 3] = self.joint_axis_p * q
        return T0 @ J


def quat_to_matrix(q_xyzw) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def axis_angle_to_matrix(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def pose_to_matrix(pose7) -> np.ndarray:
    pose7 = np.asarray(pose7, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(pose7[3:7])
    T[:3, 3] = pose7[:3]
    return T


def matrix_to_quat(R) -> np.ndarray:
    """float64 [4] (x, y, z, w) unit quaternion of a 3x3 rotation matrix (w >= 0)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


def matrix_to_pose(T) -> np.ndarray:
    """float64 [7] (px, py, pz, qx, qy, qz, qw) of a 4x4 homogeneous matrix."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def object_digest(obj: ArticulatedObject) -> str:
    """sha256 hex digest of every field of ``obj`` (arrays by their float64/int64 bytes): equal digests
    mean bit-identical objects. Used by the determinism and round-trip tests."""
    import hashlib
    import json

    h = hashlib.sha256()

    def arr(a, dtype=np.float64):
        a = np.ascontiguousarray(np.asarray(a, dtype=dtype))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())

    def part(p: Part):
        h.update(f"part {len(p.boxes)} {len(p.meshes)} {p.visual is not None} {float(p.density)!r}".encode())
        for b in p.boxes:
            arr(b.center), arr(b.half_extents), arr(b.quat_xyzw)
        for m in p.meshes + ([p.visual] if p.visual is not None else []):
            arr(m.vertices), arr(m.faces, np.int64)

    h.update(json.dumps([obj.name, obj.category, obj.joint_type, obj.handle_type, obj.variant, obj.source, obj.seed]).encode())
    h.update(json.dumps(obj.extra, sort_keys=True).encode())
    part(obj.base)
    part(obj.moving)
    arr(obj.joint_axis_p), arr(obj.part_pose_o), arr(obj.joint_limits)
    for a in (obj.handle_center_p, obj.handle_half_extents):
        h.update(b"none" if a is None else b"arr")
        if a is not None:
            arr(a)
    return h.hexdigest()


def pad_count(have: int, n: int, what: str) -> int:
    """How many padding pieces bring a part's ``have`` ``what`` (boxes, convex meshes) to ``n`` slots;
    the padding hides inside the part's first piece, so a part with none cannot be padded."""
    if have > n:
        raise ValueError(f"Part has {have} {what}, more than the {n} slots")
    if have == 0 and n > 0:
        raise ValueError(f"Cannot pad a part without {what}: the padding hides inside the first one")
    return n - have


PAD_MESH_EDGE = 0.002
"""Edge length [m] of the tetrahedra that :func:`pad_meshes` hides inside a part's first mesh."""


def pad_meshes(part: Part, n: int) -> Part:
    """A copy of ``part`` with ``n`` convex meshes: tiny regular tetrahedra (edge ``PAD_MESH_EDGE``)
    appended at the vertex mean of ``part.meshes[0]``, which lies inside that convex hull, so they
    never touch anything the hull does not. MuJoCo Warp needs the same geoms in every world; the
    padding lets objects of different convex-piece counts share one scene."""
    import dataclasses

    import trimesh

    extra = pad_count(len(part.meshes), n, "convex meshes")
    if extra == 0:
        return part
    c = np.asarray(part.meshes[0].vertices, dtype=np.float64).mean(axis=0)
    a = PAD_MESH_EDGE / np.sqrt(8.0)  # vertices (+-a, +-a, +-a) with an even number of minus signs: edge 2a*sqrt(2)
    tet = np.array([[a, a, a], [a, -a, -a], [-a, a, -a], [-a, -a, a]])
    pads = [trimesh.Trimesh(tet + c, [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], process=False)
            for _ in range(extra)]
    for m in pads:
        m.fix_normals()
    return dataclasses.replace(part, meshes=list(part.meshes) + pads)
