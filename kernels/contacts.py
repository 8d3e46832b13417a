"""Contact extraction for the contact buffer: physics contacts from ``newton.Contacts`` and the
authors' hand-tip proxy.

Physics contacts (:func:`extract_contacts`) read the rigid-contact fields of ``newton.Contacts``
(newton 1.8, ``newton/_src/sim/contacts.py``):

- ``rigid_contact_count`` int32 [1], ``rigid_contact_shape0/1`` int32 [C] (global shape ids),
- ``rigid_contact_point0/1`` vec3 [C]: contact point on each shape in that shape's BODY frame,
- ``rigid_contact_offset0/1`` vec3 [C] (body frame; surface point = point + offset; SolverMuJoCo's
  export leaves them untouched, i.e. zero in a fresh buffer),
- ``rigid_contact_normal`` vec3 [C] world frame, shape 0 -> shape 1,
- ``rigid_contact_margin0/1`` float [C] (effective radius + margin; not written by SolverMuJoCo).

"Real" contact test (MuJoCo also exports zero-force contacts inside the margin):

- with forces (recommended with SolverMuJoCo): pass ``contact_force`` = the ``CONTACT_F``
  observable (``solver.observables({ObservableKind.CONTACT_F}, contacts=contacts).contact_f``,
  passed to ``solver.step(..., observables=obs)``): spatial_vector [>= C], world frame, linear force
  first (force on shape 0). A contact is real when ``|f| > force_threshold``.
- without forces: signed separation ``dot(n, X1*p1 - X0*p0) - (margin0 + margin1)`` (Newton's
  ``contact_surface_separation``; SolverMuJoCo's export makes it MuJoCo's ``dist``); real when the
  penetration ``-separation > min_penetration`` (default 0: any overlap).

A contact counts when one shape's role is in ``target_roles`` (default: the object's moving part)
and the other's in ``agent_roles`` (default: the robot hand/fingers), in either order. The recorded
position is the surface point on the target shape, expressed in the frame of its world's part body
(``world_part_body[w]``, the moving part), written into a fixed-capacity per-env array with an
atomic slot counter (order of the kept contacts is arbitrary on CUDA, contact order on the CPU;
contacts beyond the capacity are dropped but counted).

Roles (``shape_role`` int32 [num_shapes]): 0 other, 1 robot hand/finger, 2 object moving part,
3 object base, 4 other object (pick-and-place target / object-object contacts).
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from . import _util as U

__all__ = [
    "ROLE_BASE",
    "ROLE_HAND",
    "ROLE_OBJECT",
    "ROLE_OTHER",
    "ROLE_PART",
    "extract_contacts",
    "proxy_contacts",
]

ROLE_OTHER = 0
ROLE_HAND = 1
ROLE_PART = 2
ROLE_BASE = 3
ROLE_OBJECT = 4


@wp.func
def _body_pose(body_q: wp.array(dtype=wp.transform), b: int) -> wp.transform:
    if b >= 0:
        return body_q[b]
    return wp.transform_identity()


@wp.func
def _has_role(mask: int, role: int) -> bool:
    if role < 0 or role > 30:
        return False
    return ((mask >> role) & 1) != 0


@wp.kernel
def _extract_contacts_kernel(
    contact_count: wp.array(dtype=wp.int32),  # [1]
    shape0: wp.array(dtype=wp.int32),  # [C]
    shape1: wp.array(dtype=wp.int32),  # [C]
    point0: wp.array(dtype=wp.vec3),  # [C] body frame of shape0's body
    point1: wp.array(dtype=wp.vec3),  # [C] body frame of shape1's body
    offset0: wp.array(dtype=wp.vec3),  # [C] or None
    offset1: wp.array(dtype=wp.vec3),  # [C] or None
    normal: wp.array(dtype=wp.vec3),  # [C] world, 0 -> 1
    margin0: wp.array(dtype=wp.float32),  # [C] or None
    margin1: wp.array(dtype=wp.float32),  # [C] or None
    force: wp.array(dtype=wp.spatial_vector),  # [>= C] world (force, torque) or None
    shape_role: wp.array(dtype=wp.int32),  # [S]
    shape_body: wp.array(dtype=wp.int32),  # [S]
    shape_world: wp.array(dtype=wp.int32),  # [S]
    body_q: wp.array(dtype=wp.transform),  # [B] body -> world
    world_part_body: wp.array(dtype=wp.int32),  # [E]
    world_object: wp.array(dtype=wp.int32),  # [E]
    target_roles: int,
    agent_roles: int,
    force_threshold: float,
    min_penetration: float,
    out_points: wp.array2d(dtype=wp.vec3),  # [E, cap] part frame
    out_valid: wp.array2d(dtype=wp.bool),  # [E, cap] (zeroed by the launcher)
    out_object: wp.array2d(dtype=wp.int32),  # [E, cap] (-1 by the launcher)
    out_count: wp.array(dtype=wp.int32),  # [E] real contacts found (zeroed; may exceed cap)
):
    # Thread i examines rigid contact i; a real target-vs-agent contact takes the next slot of
    # its world (atomic counter) and writes its target-side surface point in the part frame.
    i = wp.tid()
    if i >= contact_count[0]:
        return
    s0 = shape0[i]
    s1 = shape1[i]
    if s0 < 0 or s1 < 0:
        return
    r0 = shape_role[s0]
    r1 = shape_role[s1]
    side = int(-1)
    if _has_role(target_roles, r0) and _has_role(agent_roles, r1):
        side = 0
    elif _has_role(target_roles, r1) and _has_role(agent_roles, r0):
        side = 1
    if side < 0:
        return
    X0 = _body_pose(body_q, shape_body[s0])
    X1 = _body_pose(body_q, shape_body[s1])
    if force:
        if wp.length(wp.spatial_top(force[i])) <= force_threshold:
            return
    else:
        m = float(0.0)
        if margin0:
            m += margin0[i]
        if margin1:
            m += margin1[i]
        sep = wp.dot(normal[i], wp.transform_point(X1, point1[i]) - wp.transform_point(X0, point0[i])) - m
        if -sep <= min_penetration:
            return
    s = s0
    X = X0
    p = point0[i]
    if side == 0:
        if offset0:
            p = p + offset0[i]
    else:
        s = s1
        X = X1
        p = point1[i]
        if offset1:
            p = p + offset1[i]
    w = shape_world[s]
    if w < 0 or w >= world_part_body.shape[0]:
        return
    pb = world_part_body[w]
    local = p
    if shape_body[s] != pb:
        local = wp.transform_point(wp.transform_inverse(_body_pose(body_q, pb)), wp.transform_point(X, p))
    slot = wp.atomic_add(out_count, w, 1)
    if slot < out_points.shape[1]:
        out_points[w, slot] = local
        out_valid[w, slot] = True
        out_object[w, slot] = world_object[w]


def _warp_arg(x, dtype, name, device, optional=False):
    """A warp array of ``dtype`` on ``device`` from a warp array (as is) or a torch tensor (zero-copy)."""
    if x is None:
        if optional:
            return None
        raise ValueError(f"{name} is required")
    if isinstance(x, wp.array):
        if x.dtype != dtype:
            raise TypeError(f"{name}: expected warp dtype {dtype.__name__}, got {x.dtype.__name__}")
        if str(x.device) != str(U.wp_device(device)):
            raise ValueError(f"{name} is on {x.device}, expected {device}")
        return x
    if isinstance(x, np.ndarray):  # host lookup table: copied to the device (pass tensors to avoid it)
        x = torch.from_numpy(np.ascontiguousarray(x)).to(device)
    t = U.as_torch(x, name)
    if t.device != device:
        raise ValueError(f"{name} is on {t.device}, expected {device}")
    if dtype == wp.int32:
        t = t.to(torch.int32)
    elif dtype == wp.float32:
        t = t.to(torch.float32)
    elif dtype == wp.bool:
        t = t.to(torch.bool)
    else:
        t = t.to(torch.float32)
    return U.to_wp_array(t.contiguous(), None if dtype in (wp.int32, wp.float32, wp.bool) else dtype)


def _role_mask(roles) -> int:
    m = 0
    for r in roles:
        if not 0 <= int(r) <= 30:
            raise ValueError(f"roles must be in [0, 30], got {r}")
        m |= 1 << int(r)
    return m


def extract_contacts(
    contacts,
    shape_role,
    shape_body,
    shape_world,
    body_q,
    world_part_body,
    world_object,
    capacity: int = 8,
    contact_force=None,
    force_threshold: float = 1e-3,
    min_penetration: float = 0.0,
    target_roles=(ROLE_PART,),
    agent_roles=(ROLE_HAND,),
    use_offsets: bool = True,
    use_margins: bool = True,
):
    """Real robot-vs-object contacts per env, in each env's moving-part frame.

    Args:
        contacts: a ``newton.Contacts`` (or any object with its ``rigid_contact_*`` fields, as warp
            arrays or torch tensors; offsets / margins may be missing or None).
        shape_role: int32 [S] role per global shape (see module doc).
        shape_body: int32 [S] body of each shape (``model.shape_body``; -1 = static).
        shape_world: int32 [S] world of each shape (``model.shape_world``).
        body_q: [B] ``wp.transform`` body poses (``state.body_q``) or float32 [B, 7].
        world_part_body: int32 [E] body index of each world's moving part (the output frame).
        world_object: int32 [E] object id (contact-buffer row) of each world.
        capacity: C_env, contacts kept per env.
        contact_force: optional spatial_vector [>= C] (``observables.contact_f``) or float32 [>= C, 6];
            when given, the force test replaces the penetration test.
        force_threshold: [N], minimum contact force magnitude of a real contact.
        min_penetration: [m], minimum penetration depth (``-separation``) without forces.
        target_roles / agent_roles: role ids whose shape pairs count (target side is recorded).
        use_offsets / use_margins: add ``rigid_contact_offset`` to the point / ``rigid_contact_margin``
            to the separation when the fields are present.

    Returns:
        dict: ``points`` float32 [E, C_env, 3] (part frame), ``valid`` bool [E, C_env],
        ``object_ids`` int32 [E, C_env] (-1 where invalid), ``counts`` int32 [E] (real contacts
        found, may exceed C_env). Feed ``ContactBuffer.insert(object_ids, points, valid)`` directly.
    """
    bq = body_q
    if isinstance(bq, wp.array):
        dev = torch.device(wp.device_to_torch(bq.device))
    else:
        dev = U.as_torch(bq, "body_q").device
    if isinstance(bq, torch.Tensor):
        bq = U.to_wp(U.pose7(bq, "body_q", (None,)), wp.transform)
    elif bq.dtype != wp.transform:
        raise TypeError("body_q must be a wp.transform array or a float32 [B, 7] tensor")

    def field(name, dtype, optional=False):
        return _warp_arg(getattr(contacts, name, None), dtype, name, dev, optional)

    count = field("rigid_contact_count", wp.int32)
    sh0 = field("rigid_contact_shape0", wp.int32)
    sh1 = field("rigid_contact_shape1", wp.int32)
    p0 = field("rigid_contact_point0", wp.vec3)
    p1 = field("rigid_contact_point1", wp.vec3)
    nrm = field("rigid_contact_normal", wp.vec3)
    off0 = field("rigid_contact_offset0", wp.vec3, True) if use_offsets else None
    off1 = field("rigid_contact_offset1", wp.vec3, True) if use_offsets else None
    mg0 = field("rigid_contact_margin0", wp.float32, True) if use_margins else None
    mg1 = field("rigid_contact_margin1", wp.float32, True) if use_margins else None
    frc = _warp_arg(contact_force, wp.spatial_vector, "contact_force", dev, optional=True)
    C = sh0.shape[0]
    if frc is not None and frc.shape[0] < C:
        raise ValueError(f"contact_force has {frc.shape[0]} rows, fewer than the {C} contacts")
    role = _warp_arg(shape_role, wp.int32, "shape_role", dev)
    sbody = _warp_arg(shape_body, wp.int32, "shape_body", dev)
    sworld = _warp_arg(shape_world, wp.int32, "shape_world", dev)
    if not (role.shape[0] == sbody.shape[0] == sworld.shape[0]):
        raise ValueError("shape_role, shape_body and shape_world must have one entry per shape")
    wpb = _warp_arg(world_part_body, wp.int32, "world_part_body", dev)
    wobj = _warp_arg(world_object, wp.int32, "world_object", dev)
    E = wpb.shape[0]
    if wobj.shape[0] != E:
        raise ValueError("world_part_body and world_object must have one entry per world")
    cap = int(capacity)
    out_pts = torch.zeros((E, cap, 3), dtype=torch.float32, device=dev)
    out_valid = torch.zeros((E, cap), dtype=torch.bool, device=dev)
    out_obj = torch.full((E, cap), -1, dtype=torch.int32, device=dev)
    out_cnt = torch.zeros((E,), dtype=torch.int32, device=dev)
    if C > 0 and E > 0:
        U.launch(
            _extract_contacts_kernel,
            (C,),
            [
                count, sh0, sh1, p0, p1, off0, off1, nrm, mg0, mg1, frc,
                role, sbody, sworld, bq, wpb, wobj,
                _role_mask(target_roles), _role_mask(agent_roles),
                float(force_threshold), float(min_penetration),
                U.to_wp(out_pts, wp.vec3), U.to_wp(out_valid), U.to_wp(out_obj), U.to_wp(out_cnt),
            ],
            dev,
        )
    return {"points": out_pts, "valid": out_valid, "object_ids": out_obj, "counts": out_cnt}


# ------------------------------------------------------------------------------------------------
# Authors' proxy: hand tip near the moving part while the joint moves
# ------------------------------------------------------------------------------------------------


@wp.kernel
def _proxy_kernel(
    hand_tip: wp.array(dtype=wp.vec3),  # [E] world
    part_pose: wp.array(dtype=wp.transform),  # [E] part -> world
    joint_qd: wp.array(dtype=wp.float32),  # [E]
    object_ids: wp.array(dtype=wp.int32),  # [E]
    part_points: wp.array2d(dtype=wp.vec3),  # [K, N] moving-part points, part frame
    near2: float,
    min_speed: float,
    out_points: wp.array2d(dtype=wp.vec3),  # [E, 1]
    out_valid: wp.array2d(dtype=wp.bool),  # [E, 1]
    out_object: wp.array2d(dtype=wp.int32),  # [E, 1]
):
    # Thread e: hand tip of env e in the part frame; a contact when the joint speed exceeds
    # min_speed and some moving-part point lies within `near` of the tip.
    e = wp.tid()
    k = object_ids[e]
    tip = wp.transform_point(wp.transform_inverse(part_pose[e]), hand_tip[e])
    ok = bool(False)
    if wp.abs(joint_qd[e]) > min_speed:
        for n in range(part_points.shape[1]):
            d = part_points[k, n] - tip
            if wp.dot(d, d) < near2:
                ok = True
                break
    out_points[e, 0] = tip
    out_valid[e, 0] = ok
    if ok:
        out_object[e, 0] = k
    else:
        out_object[e, 0] = -1


def proxy_contacts(hand_tip_world, part_pose_world, joint_qd, object_ids, part_points, near: float = 0.05,
                   min_speed: float = 1e-3):
    """The public implementation's contact proxy (an option; physics contacts are the default).

    Args:
        hand_tip_world: float32 [E, 3].
        part_pose_world: [E, 7] moving-part pose.
        joint_qd: float32 [E] joint speed of the task joint.
        object_ids: int32 [E].
        part_points: float32 [K, N, 3] moving-part points (part frame) defining "near the part".
        near: [m] distance from the tip to the nearest part point.
        min_speed: joint speed [rad/s or m/s] above which the part "moves".

    Returns:
        dict like :func:`extract_contacts` with C_env = 1 (``points`` is the tip in the part frame).
    """
    tip = U.float3(hand_tip_world, "hand_tip_world", (None,))
    E = tip.shape[0]
    pose = U.pose7(part_pose_world, "part_pose_world", (E,))
    qd = U.as_torch(joint_qd, "joint_qd").reshape(-1)
    U.check_shape(qd, "joint_qd", (E,))
    qd = qd.to(torch.float32).contiguous()
    ids = U.int32(object_ids, "object_ids", (E,))
    pts = U.float3(part_points, "part_points", (None, None))
    dev = U.same_device(tip, pose, qd, ids, pts)
    out_pts = torch.zeros((E, 1, 3), dtype=torch.float32, device=dev)
    out_valid = torch.zeros((E, 1), dtype=torch.bool, device=dev)
    out_obj = torch.full((E, 1), -1, dtype=torch.int32, device=dev)
    if E:
        U.launch(
            _proxy_kernel,
            (E,),
            [
                U.to_wp(tip, wp.vec3), U.to_wp(pose, wp.transform), U.to_wp(qd), U.to_wp(ids), U.to_wp(pts, wp.vec3),
                float(near) * float(near), float(min_speed),
                U.to_wp(out_pts, wp.vec3), U.to_wp(out_valid), U.to_wp(out_obj),
            ],
            dev,
        )
    counts = out_valid[:, 0].to(torch.int32)
    return {"points": out_pts, "valid": out_valid, "object_ids": out_obj, "counts": counts}
