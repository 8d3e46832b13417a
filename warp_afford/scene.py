"""k objects x n replicas -> one Newton model of k*n worlds, stepped by SolverMuJoCo (MuJoCo Warp).

World ``w`` holds object ``w // n`` (replicas of one object are contiguous) and one Franka. All
worlds share one coordinate frame (MuJoCo Warp simulates each world separately, so they may
overlap): ``p_world`` is also every env's own frame. The object frame of every object is placed at
the world origin; the robot mount (slider origin) sits in front of the target part, facing +x.

Topology rule of SolverMuJoCo: every world has the same bodies, joints (types and order) and, for
primitive shapes, the same shapes per body; geometry (box sizes, poses, meshes) differs per world.
The procedural generators pad box counts to fixed slots per joint type; convex-mesh counts must
match too (checked; Newton 1.8 gives MuJoCo Warp per-world mesh data, tested).

Per-shape roles (``shape_role``, int32 [num_shapes]) drive contact extraction:
``ROLE_OTHER`` (ground, arm links), ``ROLE_HAND`` (hand and fingers), ``ROLE_PART`` (the object's
moving part), ``ROLE_BASE`` (the object's fixed base).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np
import warp as wp

from .assets.spec import ArticulatedObject
from .robot import RobotCfg, RobotLayout, franka_builder

ROLE_OTHER, ROLE_HAND, ROLE_PART, ROLE_BASE = 0, 1, 2, 3


@dataclass
class SceneCfg:
    """Scene options."""

    robot: RobotCfg = field(default_factory=RobotCfg)
    robot_standoff: float = 0.75
    """Distance from the object's front face to the robot mount along -x [m]."""
    spring_stiffness: float = 30.0
    """Return spring of the object joint [N m/rad or N/m] (RLAfford: 30)."""
    spring_effort: float = 4.0
    """Maximum spring effort [N m or N] (RLAfford: 4)."""
    joint_friction: float = 2.0
    """Object joint friction loss (RLAfford: 2)."""
    part_damping: float = 1.0
    """Passive damping of the object joint."""
    contact_gap: float = 0.01
    """Contact detection gap of the object's shapes [m]."""
    nconmax: int | None = None
    """Contact capacity per world (MuJoCo Warp); None sizes it from the scene (:func:`contact_capacity`).
    MuJoCo Warp pools ``nconmax * num_worlds`` contacts across worlds; overflow is detected every step."""
    contacts_per_geom: float = 3.0
    """Sizing rule of ``nconmax=None``: contacts per collidable geom of one world. Scripted open / close /
    pull / push motions on shipped objects peak at 13-40 contacts in a world of 37 geoms (docs/results)."""
    njmax: int | None = None
    """Constraint-row capacity per world; None: 4 rows per contact (pyramidal cone, condim 3) plus one limit
    and one friction row per DoF, plus 16."""
    solver_iterations: int = 20
    ls_iterations: int = 10


@dataclass
class Scene:
    """A built scene: Newton model, solver, and the index maps the env needs."""

    model: object
    solver: object
    objects: list
    """The k distinct objects (ArticulatedObject), object id = index."""
    num_replicas: int
    world_object: np.ndarray
    """int32 [W]: object id of each world."""
    robot: RobotLayout
    """Robot layout of world 0 (local indices are the same in every world)."""
    bodies_per_world: int
    dofs_per_world: int
    coords_per_world: int
    base_body_local: int
    part_body_local: int
    part_dof_local: int
    """Local DoF (and coordinate) index of the object's joint."""
    mount_pos_world: np.ndarray
    """float32 [W, 3]: robot mount (slider origin) per world."""
    shape_role: np.ndarray
    """int32 [num_shapes]: ROLE_* of every shape."""
    part_q_limits: np.ndarray
    """float32 [K, 2]: object joint limits per object."""
    nconmax: int
    njmax: int

    @property
    def num_worlds(self) -> int:
        return len(self.world_object)


def _add_part_geometry(builder, body: int, part, cfg_shape, role: int, roles: list, ground: int | None = None):
    import newton

    for box in part.boxes:
        xf = wp.transform(wp.vec3(*box.center), wp.quat(*box.quat_xyzw))
        s = builder.add_shape_box(body, xform=xf, hx=float(box.half_extents[0]), hy=float(box.half_extents[1]),
                                  hz=float(box.half_extents[2]), cfg=cfg_shape)
        roles.append((s, role))
        if ground is not None:
            builder.add_shape_collision_filter_pair(s, ground)
    for mesh in part.meshes:
        m = newton.Mesh(np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int32).reshape(-1))
        s = builder.add_shape_convex_hull(body, mesh=m, cfg=cfg_shape)
        roles.append((s, role))
        if ground is not None:
            builder.add_shape_collision_filter_pair(s, ground)


def object_front_x(obj: ArticulatedObject) -> float:
    """x of the object's front (most negative x of its geometry at q = 0), object frame [m]."""
    base_min = obj.base.surface_mesh().bounds[0, 0]
    part_mesh = obj.moving.surface_mesh().copy()
    part_mesh.apply_transform(obj.part_pose_at(0.0))
    return float(min(base_min, part_mesh.bounds[0, 0]))


def robot_mount(obj: ArticulatedObject, standoff: float) -> np.ndarray:
    """Robot mount position (object frame == world frame): in front of the target part, on the ground."""
    part_mesh = obj.moving.surface_mesh().copy()
    part_mesh.apply_transform(obj.part_pose_at(0.0))
    y = float(part_mesh.bounds[:, 1].mean())
    return np.array([object_front_x(obj) - standoff, y, 0.0])


def _object_world(obj: ArticulatedObject, robot_tpl, layout: RobotLayout, base_links: set, cfg: SceneCfg):
    """A ModelBuilder holding one world: ground plane, the robot at its mount, the object.

    Returns (builder, shape roles int32 [shapes], mount position [3], (base body, part body, part DoF) local).
    """
    import newton

    b = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    b.rigid_gap = cfg.contact_gap
    ground = b.add_ground_plane()
    roles: list[tuple[int, int]] = [(ground, ROLE_OTHER)]
    mount = robot_mount(obj, cfg.robot_standoff)
    shape0 = b.shape_count
    b.add_builder(robot_tpl, xform=wp.transform(wp.vec3(*mount), wp.quat_identity()))
    for s in range(robot_tpl.shape_count):
        body = robot_tpl.shape_body[s]
        is_hand = body == layout.hand_body or body in layout.finger_bodies
        roles.append((shape0 + s, ROLE_HAND if is_hand else ROLE_OTHER))
        if body in base_links:  # the slider carriage and link0 rest on the ground
            b.add_shape_collision_filter_pair(shape0 + s, ground)
    # Object: fixed base at the world origin, moving part on its joint.
    base = b.add_link(xform=wp.transform_identity(), label=f"{obj.name}/base")
    jb = b.add_joint_fixed(-1, base, parent_xform=wp.transform_identity(), label=f"{obj.name}/base_fixed")
    _add_part_geometry(b, base, obj.base, newton.ModelBuilder.ShapeConfig(density=obj.base.density), ROLE_BASE,
                       roles, ground)  # the fixed base never needs ground contacts
    T0 = obj.part_pose_o
    part_xf = wp.transform(wp.vec3(*T0[:3]), wp.quat(*T0[3:7]))
    part = b.add_link(xform=part_xf, label=f"{obj.name}/part")
    lo, hi = obj.joint_limits
    common = dict(
        parent_xform=part_xf, child_xform=wp.transform_identity(), axis=wp.vec3(*obj.joint_axis_p),
        limit_lower=lo, limit_upper=hi, target_ke=cfg.spring_stiffness, target_kd=0.0,
        effort_limit=cfg.spring_effort, friction=cfg.joint_friction, damping=cfg.part_damping,
        armature=0.01, label=f"{obj.name}/joint",
    )
    if obj.joint_type == "revolute":
        jp = b.add_joint_revolute(base, part, **common)
    else:
        jp = b.add_joint_prismatic(base, part, **common)
    _add_part_geometry(b, part, obj.moving, newton.ModelBuilder.ShapeConfig(density=obj.moving.density), ROLE_PART,
                       roles)
    b.add_articulation([jb, jp], label=f"{obj.name}/articulation")
    role_arr = np.zeros(b.shape_count, dtype=np.int32)
    for s, r in roles:
        role_arr[s] = r
    return b, role_arr, mount, (base, part, b.joint_dof_count - 1)


def _pad_mesh_slots(objects: list) -> list:
    """Mesh objects (PartNet) padded to the scene's largest base / part convex-piece counts
    (:func:`assets.spec.pad_meshes`: copies; the given objects are not changed)."""
    import dataclasses

    from .assets.spec import pad_meshes

    mesh = [o for o in objects if o.base.meshes and o.moving.meshes]
    if len(mesh) != len(objects):
        return objects  # box objects (or a mix: refused by the count check)
    nb = max(len(o.base.meshes) for o in objects)
    np_ = max(len(o.moving.meshes) for o in objects)
    return [o if (len(o.base.meshes), len(o.moving.meshes)) == (nb, np_) else
            dataclasses.replace(o, base=pad_meshes(o.base, nb), moving=pad_meshes(o.moving, np_)) for o in objects]


def check_capacity_cfg(cfg: SceneCfg) -> None:
    """Refuse capacity settings that cannot size a solver, by name (before the scene is built).

    Raises:
        ValueError: if ``cfg.nconmax`` / ``cfg.njmax`` is set but not a positive integer, or
            ``cfg.contacts_per_geom`` is not a finite positive number.
    """
    for name in ("nconmax", "njmax"):
        v = getattr(cfg, name)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1):
            raise ValueError(f"scene__{name}={v!r} must be a positive integer (or None to size it from the scene)")
    c = cfg.contacts_per_geom
    if isinstance(c, bool) or not isinstance(c, int | float | np.integer | np.floating) or not (0 < c < math.inf):
        raise ValueError(f"scene__contacts_per_geom={c!r} must be a finite number > 0 (contacts per collidable geom)")


def rows_per_contact(model) -> int:
    """Constraint rows of one contact under the pyramidal cone: ``2 * (condim - 1)`` for the largest
    condim among the model's shapes (Newton's ``mujoco:condim``, 3 unless an asset sets it; condim 1: 1)."""
    condim = getattr(getattr(model, "mujoco", None), "condim", None)
    c = int(np.max(condim.numpy(), initial=1)) if condim is not None else 3
    return max(1, 2 * (c - 1))


def contact_capacity(model, num_worlds: int, cfg: SceneCfg) -> tuple[int, int]:
    """(nconmax, njmax) per world for a finalized model of ``num_worlds`` identical-topology worlds.

    ``nconmax = ceil(cfg.contacts_per_geom * G)`` with G the collidable geoms (shapes with the collide flag,
    the ground plane included) of one world, so an object with more convex pieces gets more room;
    ``njmax = R * nconmax + 2 * dofs + 16`` with R the rows of one contact (:func:`rows_per_contact`: 4 at
    condim 3). Explicit ``cfg.nconmax`` / ``cfg.njmax`` win.

    Raises:
        ValueError: as :func:`check_capacity_cfg`.
    """
    import newton

    check_capacity_cfg(cfg)
    if cfg.nconmax is not None:
        nconmax = int(cfg.nconmax)
    else:
        flags = model.shape_flags.numpy()
        collide = int(np.count_nonzero(flags & int(newton.ShapeFlags.COLLIDE_SHAPES)))
        per_world = collide // num_worlds  # every world has the same geoms (MuJoCo Warp's rule)
        # exact rational product, so 2.2 * 25 is 55 (float: 55.000000000000007 -> 56)
        nconmax = math.ceil(Fraction(str(float(cfg.contacts_per_geom))) * per_world)
    dofs = model.joint_dof_count // num_worlds
    njmax = int(cfg.njmax) if cfg.njmax is not None else rows_per_contact(model) * nconmax + 2 * dofs + 16
    return nconmax, njmax


def build_scene(objects: list[ArticulatedObject], num_envs: int, device, cfg: SceneCfg | None = None) -> Scene:
    """Build the Newton model and SolverMuJoCo for ``num_envs`` worlds over ``objects``.

    Raises:
        ValueError: if num_envs is not a positive multiple of len(objects), or the objects'
            topology differs (joint types, box slot counts).
    """
    import newton

    cfg = cfg or SceneCfg()
    check_capacity_cfg(cfg)
    k = len(objects)
    if k == 0:
        raise ValueError("No objects given: pass at least one object (objects=None uses the shipped set)")
    if num_envs <= 0 or num_envs % k != 0:
        raise ValueError(
            f"num_envs={num_envs} is not a positive multiple of the object count {k}: use num_envs = {k} * replicas "
            f"(e.g. {k * max(1, round(num_envs / k))})"
        )
    n = num_envs // k
    objects = _pad_mesh_slots(objects)
    jt = objects[0].joint_type
    nb, np_ = len(objects[0].base.boxes), len(objects[0].moving.boxes)
    for o in objects:
        if o.joint_type != jt:
            raise ValueError(
                f"Object {o.name!r} has a {o.joint_type} joint but {objects[0].name!r} has a {jt} joint: "
                "all objects of one scene must share topology (one task's joint type)"
            )
        meshes, meshes0 = (len(o.base.meshes), len(o.moving.meshes)), (len(objects[0].base.meshes), len(objects[0].moving.meshes))
        if meshes != meshes0:
            raise ValueError(
                f"Object {o.name!r} has {meshes[0]} base / {meshes[1]} part convex meshes but {objects[0].name!r} has "
                f"{meshes0[0]} / {meshes0[1]}: MuJoCo Warp needs the same geoms in every world, so box "
                "(procedural) and mesh (PartNet) objects cannot share one scene"
            )
        if len(o.base.boxes) != nb or len(o.moving.boxes) != np_:
            raise ValueError(
                f"Object {o.name!r} has {len(o.base.boxes)} base / {len(o.moving.boxes)} part boxes but "
                f"{objects[0].name!r} has {nb} / {np_}: box slot counts must match (pad with assets.procedural.pad_boxes)"
            )

    robot_tpl, layout = franka_builder(cfg.robot)
    base_links = set(range(3 if cfg.robot.slider_base else 1))
    world_object = np.repeat(np.arange(k, dtype=np.int32), n)
    mounts = np.zeros((num_envs, 3), dtype=np.float32)
    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    roles = np.zeros(0, dtype=np.int32)
    base_local = part_local = part_dof_local = -1
    for i, obj in enumerate(objects):
        # One world template per object (its own ground plane, robot and object), replicated n times
        # in one batched pass: worlds of object i are contiguous.
        tpl, tpl_roles, mount, (base_local, part_local, part_dof_local) = _object_world(obj, robot_tpl, layout,
                                                                                        base_links, cfg)
        builder.replicate(tpl, n)
        roles = np.concatenate([roles, np.tile(tpl_roles, n)])
        mounts[i * n : (i + 1) * n] = mount

    model = builder.finalize(device=device)
    if len(roles) != model.shape_count:
        raise RuntimeError(f"shape roles ({len(roles)}) do not cover the model's {model.shape_count} shapes")
    shape_role = roles.astype(np.int32)
    nconmax, njmax = contact_capacity(model, num_envs, cfg)
    solver = newton.solvers.SolverMuJoCo(
        model,
        nconmax=nconmax,
        njmax=njmax,
        iterations=cfg.solver_iterations,
        ls_iterations=cfg.ls_iterations,
        cone="pyramidal",
        integrator="implicitfast",
    )
    # Overflows are read from the OVERFLOW observable and counted by the env (capacity overflow ->
    # counted reset, iteration limits -> logged); MuJoCo Warp's in-kernel printf warnings for the
    # same events would only flood the logs (seen on an H100: one per line-search limit hit).
    solver.mjw_model.opt.warn_overflow = 0
    # What the solver allocated: Newton raises a too-small capacity to the initial state's contacts
    # and rows (with a warning), so record its sizes, not the request.
    nconmax = int(solver.mjw_data.naconmax) // num_envs
    njmax = int(solver.mjw_data.njmax)
    limits = np.array([o.joint_limits for o in objects], dtype=np.float32)
    return Scene(
        model=model,
        solver=solver,
        objects=list(objects),
        num_replicas=n,
        world_object=world_object,
        robot=layout,
        bodies_per_world=model.body_count // num_envs,
        dofs_per_world=model.joint_dof_count // num_envs,
        coords_per_world=model.joint_coord_count // num_envs,
        base_body_local=base_local,
        part_body_local=part_local,
        part_dof_local=part_dof_local,
        mount_pos_world=mounts,
        shape_role=shape_role,
        part_q_limits=limits,
        nconmax=nconmax,
        njmax=njmax,
    )

