"""Contact extraction (synthetic newton.Contacts-like arrays vs a NumPy twin, the hand-tip proxy,
and a tiny real Newton + SolverMuJoCo scene), CPU Warp."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from warp_afford.assets.spec import quat_to_matrix  # float64 NumPy pose algebra
from warp_afford.kernels import (
    ROLE_BASE,
    ROLE_HAND,
    ROLE_OTHER,
    ROLE_PART,
    ContactBuffer,
    extract_contacts,
    proxy_contacts,
)




def apply_pose(pose, p):
    return quat_to_matrix(pose[3:]) @ p + pose[:3]


def apply_inverse(pose, p):
    return quat_to_matrix(pose[3:]).T @ (p - pose[:3])


def extract_numpy(c, role, sbody, sworld, body_q, wpb, wobj, cap, force=None, thr=1e-3, min_pen=0.0,
                  targets=(ROLE_PART,), agents=(ROLE_HAND,)):
    E = len(wpb)
    pts = np.zeros((E, cap, 3), np.float32)
    valid = np.zeros((E, cap), bool)
    obj = np.full((E, cap), -1, np.int32)
    cnt = np.zeros(E, np.int32)
    ident = np.array([0, 0, 0, 0, 0, 0, 1.0])
    pose = lambda b: body_q[b].astype(np.float64) if b >= 0 else ident  # noqa: E731
    for i in range(int(c.rigid_contact_count[0])):
        s0, s1 = int(c.rigid_contact_shape0[i]), int(c.rigid_contact_shape1[i])
        if role[s0] in targets and role[s1] in agents:
            s, side = s0, 0
        elif role[s1] in targets and role[s0] in agents:
            s, side = s1, 1
        else:
            continue
        p0w = apply_pose(pose(sbody[s0]), c.rigid_contact_point0[i].numpy().astype(np.float64))
        p1w = apply_pose(pose(sbody[s1]), c.rigid_contact_point1[i].numpy().astype(np.float64))
        if force is not None:
            if np.linalg.norm(force[i, :3]) <= thr:
                continue
        else:
            margins = (c.rigid_contact_margin0[i] + c.rigid_contact_margin1[i]).item()
            sep = c.rigid_contact_normal[i].numpy() @ (p1w - p0w) - margins
            if -sep <= min_pen:
                continue
        p = (c.rigid_contact_point0 if side == 0 else c.rigid_contact_point1)[i].numpy().astype(np.float64)
        p = p + (c.rigid_contact_offset0 if side == 0 else c.rigid_contact_offset1)[i].numpy()
        w = sworld[s]
        local = apply_inverse(pose(wpb[w]), apply_pose(pose(sbody[s]), p)) if sbody[s] != wpb[w] else p
        if cnt[w] < cap:
            pts[w, cnt[w]], valid[w, cnt[w]], obj[w, cnt[w]] = local, True, wobj[w]
        cnt[w] += 1
    return pts, valid, obj, cnt


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(0)
    # shapes: hand/part/base of world 0, hand/part of world 1, hand finger 2 of world 1, ground
    role = np.array([ROLE_HAND, ROLE_PART, ROLE_BASE, ROLE_HAND, ROLE_PART, ROLE_HAND, ROLE_OTHER], np.int32)
    sbody = np.array([0, 1, 2, 3, 4, 5, -1], np.int32)
    sworld = np.array([0, 0, 0, 1, 1, 1, -1], np.int32)
    q = rng.normal(size=(6, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    body_q = np.concatenate([rng.uniform(-1, 1, (6, 3)), q], 1).astype(np.float32)
    wpb = np.array([1, 4], np.int32)
    wobj = np.array([7, 3], np.int32)
    C = 60
    pairs_w0 = [(0, 1), (1, 0), (0, 2), (2, 1), (1, 6), (0, 0)]
    pairs_w1 = [(3, 4), (4, 5), (5, 4), (4, 6), (3, 5)]
    pairs = [(pairs_w0 + pairs_w1)[i] for i in rng.integers(0, 11, C)]
    n = rng.normal(size=(C, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    f = np.zeros((C + 4, 6), np.float32)  # observables are longer than the rigid contacts
    f[:C, :3] = rng.normal(size=(C, 3)) * (rng.random((C, 1)) < 0.5)  # half are zero-force margin contacts
    c = SimpleNamespace(
        rigid_contact_count=torch.tensor([C - 5], dtype=torch.int32),  # trailing rows are stale
        rigid_contact_shape0=torch.tensor([p[0] for p in pairs], dtype=torch.int32),
        rigid_contact_shape1=torch.tensor([p[1] for p in pairs], dtype=torch.int32),
        rigid_contact_point0=torch.from_numpy(rng.normal(size=(C, 3)).astype(np.float32) * 0.1),
        rigid_contact_point1=torch.from_numpy(rng.normal(size=(C, 3)).astype(np.float32) * 0.1),
        rigid_contact_offset0=torch.from_numpy(rng.normal(size=(C, 3)).astype(np.float32) * 0.01),
        rigid_contact_offset1=torch.from_numpy(rng.normal(size=(C, 3)).astype(np.float32) * 0.01),
        rigid_contact_normal=torch.from_numpy(n.astype(np.float32)),
        rigid_contact_margin0=torch.from_numpy(rng.uniform(0, 0.01, C).astype(np.float32)),
        rigid_contact_margin1=torch.from_numpy(rng.uniform(0, 0.01, C).astype(np.float32)),
    )
    return c, role, sbody, sworld, body_q, wpb, wobj, f


def _check(got, ref):
    np.testing.assert_array_equal(got["counts"].numpy(), ref[3])
    np.testing.assert_array_equal(got["valid"].numpy(), ref[1])
    np.testing.assert_array_equal(got["object_ids"].numpy(), ref[2])
    np.testing.assert_allclose(got["points"].numpy(), ref[0], atol=1e-5)


@pytest.mark.parametrize("use_force", [True, False])
def test_synthetic_against_numpy(synthetic, use_force):
    c, role, sbody, sworld, body_q, wpb, wobj, f = synthetic
    force = f if use_force else None
    for cap in (3, 64):
        got = extract_contacts(c, torch.from_numpy(role), torch.from_numpy(sbody), torch.from_numpy(sworld),
                               torch.from_numpy(body_q), torch.from_numpy(wpb), torch.from_numpy(wobj), capacity=cap,
                               contact_force=None if force is None else torch.from_numpy(force))
        ref = extract_numpy(c, role, sbody, sworld, body_q, wpb, wobj, cap, force=force)
        _check(got, ref)
        assert ref[3].min() > 0  # both worlds have real contacts in this case
    # base contacts too, when the base is a target role
    got = extract_contacts(c, role, sbody, sworld, torch.from_numpy(body_q), wpb, wobj, capacity=64,
                           contact_force=None if force is None else torch.from_numpy(force),
                           target_roles=(ROLE_PART, ROLE_BASE))
    ref = extract_numpy(c, role, sbody, sworld, body_q, wpb, wobj, 64, force=force, targets=(ROLE_PART, ROLE_BASE))
    _check(got, ref)


def test_output_feeds_contact_buffer(synthetic):
    c, role, sbody, sworld, body_q, wpb, wobj, f = synthetic
    got = extract_contacts(c, role, sbody, sworld, torch.from_numpy(body_q), wpb, wobj, capacity=4,
                           contact_force=torch.from_numpy(f))
    cb = ContactBuffer(8, 16, seed=0)
    cb.insert(got["object_ids"], got["points"], got["valid"])
    n = got["valid"].sum(1).numpy()
    assert cb.counts[7] == n[0] and cb.counts[3] == n[1] and int(cb.counts.sum()) == n.sum()
    np.testing.assert_array_equal(cb.records[7, : n[0]].numpy(), got["points"][0, : n[0]].numpy())


def test_proxy_contacts():
    rng = np.random.default_rng(1)
    part_pts = rng.uniform(-0.1, 0.1, (2, 30, 3)).astype(np.float32)
    pose = np.array([[1, 0, 0, 0, 0, 0, 1], [0, 1, 0, 0, 0, np.sin(0.3), np.cos(0.3)], [0, 0, 0, 0, 0, 0, 1]],
                    np.float32)
    ids = np.array([0, 1, 1], np.int32)
    # env 0: tip on a part point, joint moving; env 1: on a point but joint still; env 2: far away
    tip = np.stack([apply_pose(pose[0], part_pts[0, 3]), apply_pose(pose[1], part_pts[1, 5]), [5.0, 5, 5]])
    qd = np.array([0.5, 0.0, 0.5], np.float32)
    out = proxy_contacts(torch.from_numpy(tip.astype(np.float32)), torch.from_numpy(pose), torch.from_numpy(qd),
                         torch.from_numpy(ids), torch.from_numpy(part_pts), near=0.01)
    assert out["valid"][:, 0].tolist() == [True, False, False]
    assert out["object_ids"][:, 0].tolist() == [0, -1, -1]
    np.testing.assert_allclose(out["points"][0, 0].numpy(), part_pts[0, 3], atol=1e-5)  # tip in part frame


# ---------------------------------------------------------------- a real Newton scene


def test_newton_finger_pushes_hinged_panel():
    newton = pytest.importorskip("newton")
    import warp as wp

    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    b.begin_world()
    panel = b.add_link(mass=1.0)  # part frame = panel body frame, hinge along z at its origin
    b.add_shape_box(panel, xform=wp.transform((0.0, 0.3, 0.4), wp.quat_identity()), hx=0.02, hy=0.3, hz=0.4)
    j0 = b.add_joint_revolute(-1, panel, axis=(0.0, 0.0, 1.0), limit_lower=-1.5, limit_upper=1.5, damping=2.0)
    finger = b.add_link(mass=0.2)
    b.add_shape_box(finger, hx=0.02, hy=0.02, hz=0.02)
    j1 = b.add_joint_prismatic(-1, finger, parent_xform=wp.transform((-0.2, 0.4, 0.4), wp.quat_identity()),
                               axis=(1.0, 0.0, 0.0), target_ke=200.0, target_kd=20.0, limit_lower=-1.0, limit_upper=1.0)
    b.add_articulation([j0])
    b.add_articulation([j1])
    b.end_world()
    model = b.finalize(device="cpu")
    solver = newton.solvers.SolverMuJoCo(model)
    s0, s1 = model.state(), model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    ctrl = model.control()
    ctrl.joint_target_q.assign(np.array([0.0, 0.3], np.float32))  # drive the finger into the panel
    contacts = newton.Contacts(solver.get_max_contact_count(), 0, device="cpu")
    obs = solver.observables({solver.ObservableKind.CONTACT_F}, contacts=contacts)
    role = np.zeros(model.shape_count, np.int32)
    sb = model.shape_body.numpy()
    role[sb == panel] = ROLE_PART
    role[sb == finger] = ROLE_HAND
    world = (np.array([panel], np.int32), np.array([5], np.int32))

    solver.step(s0, s1, ctrl, contacts, 1.0 / 120.0, observables=obs)
    s0, s1 = s1, s0
    # the finger starts 0.16 m from the panel: whatever MuJoCo reports inside its margin is not real
    for kw in ({"contact_force": obs.contact_f}, {}):
        early = extract_contacts(contacts, role, model.shape_body, model.shape_world, s0.body_q, *world, **kw)
        assert int(early["counts"][0]) == 0
    for _ in range(39):
        solver.step(s0, s1, ctrl, contacts, 1.0 / 120.0, observables=obs)
        s0, s1 = s1, s0

    args = (contacts, role, model.shape_body, model.shape_world, s0.body_q, *world)
    out = extract_contacts(*args, capacity=8, contact_force=obs.contact_f)
    n = int(out["counts"][0])
    assert n > 0 and out["valid"][0].sum() == min(n, 8)
    assert s0.joint_q.numpy()[0] != 0.0  # the panel swung
    pts = out["points"][0][out["valid"][0]].numpy()
    np.testing.assert_allclose(pts[:, 0], -0.02, atol=2e-3)  # on the panel's pushed face, part frame
    assert np.all((pts[:, 1] > 0.0) & (pts[:, 1] < 0.6) & (pts[:, 2] > 0.0) & (pts[:, 2] < 0.8))
    assert np.all(out["object_ids"][0][out["valid"][0]].numpy() == 5)
    # forces were what made these contacts "real": with a huge threshold none is left
    none = extract_contacts(*args, capacity=8, contact_force=obs.contact_f, force_threshold=1e6)
    assert int(none["counts"][0]) == 0


def test_proxy_tip_in_rotated_part_frame():
    from warp_afford.kernels import proxy_contacts
    pts = np.array([[[0.3, 0.1, 0.0], [5.0, 5.0, 5.0]]], np.float32)
    a = 0.9
    pose = np.array([[0.2, -0.1, 0.3, 0, 0, np.sin(a / 2), np.cos(a / 2)]], np.float32)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    tip = (R @ pts[0, 0] + pose[0, :3]).astype(np.float32)[None]
    out = proxy_contacts(torch.from_numpy(tip), torch.from_numpy(pose), torch.tensor([0.5]),
                         torch.zeros(1, dtype=torch.int32), torch.from_numpy(pts), near=0.01)
    assert out["valid"][0, 0]
    np.testing.assert_allclose(out["points"][0, 0].numpy(), pts[0, 0], atol=1e-5)
