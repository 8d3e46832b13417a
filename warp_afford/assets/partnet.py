"""PartNet-Mobility loader: ``mobility.urdf`` + ``semantics.txt`` + ``textured_objs/*.obj`` -> ArticulatedObjects.

As in the paper, every door (hinge joint on a link labelled ``door``) and every drawer (slider joint on
a link labelled ``drawer``) becomes its own object: that joint's child subtree is the moving part and
every other link is frozen into the base with all other joints at their closed value
``clip(0, lower, upper)`` (continuous: 0). Geometry is scaled by ``scale`` (0.7 by default).

Frames. PartNet-Mobility meshes are y up with the front facing +z. The fixed rotation

    R_YUP_TO_ZUP = Rz(-pi/2) @ Rx(pi/2):   +y -> +z (up),  +z -> -x (front),  +x -> -y

maps them to this project's object frame (z up, front -x). PartNet-Mobility URDFs already contain it:
their root link ``base`` holds the body through a fixed joint with ``rpy="pi/2 0 -pi/2"``. With
``y_up=None`` (auto) the loader applies ``R_YUP_TO_ZUP`` only when no fixed joint at the root carries
that rotation; pass ``y_up=True`` / ``False`` to force it. The object origin is then moved to the
bottom centre of the closed object's bounding box (all visual meshes). The part frame is the
target joint's child link frame (its origin lies on the joint axis, as URDF requires), and
``joint_axis_p`` is the URDF axis (child frame) times the opening sign, so +q opens:

- finite limits: the sign points to the farther limit from the closed value (ties: the direction that
  moves the part's centroid towards -x); the range is that distance (prismatic: times ``scale``);
- continuous joints: the direction that moves the part's centroid towards -x, range ``CONTINUOUS_RANGE``.

Handles: links of the moving subtree labelled ``handle`` in ``semantics.txt`` and ``<visual>``
elements of the moving subtree whose ``name`` starts with ``handle``; the one farthest from the hinge
axis (doors) or the largest (drawers) gives ``handle_center_p`` (bbox centre, part frame) and
``handle_half_extents``; ``handle_type`` is a heuristic, 'bar' if elongated else 'knob' ('none' if no
handle). Collision: each body's ``<collision>`` meshes (``<visual>`` ones when a link has none) go
through ``convex_decompose`` (convex components kept as their hulls, the rest through CoACD, at most
``max_convex_pieces`` pieces); the visual meshes are kept as ``Part.visual`` for point sampling.
Variants: ``door_left`` / ``door_right`` (one door, hinge on the +y / -y side of the door),
``two_doors_left`` / ``two_doors_right`` (several doors), ``drawer`` / ``drawer_with_door``.

Command line: ``python -m warp_afford.assets.partnet FOLDER... --out DIR`` converts to ``.usda``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .spec import ArticulatedObject, Part, axis_angle_to_matrix, matrix_to_pose

R_YUP_TO_ZUP = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""float64 [3, 3]: PartNet-Mobility mesh frame (y up, front +z) -> object frame (z up, front -x)."""
CONTINUOUS_RANGE = 0.5 * np.pi
"""Opening range given to continuous (limitless) hinge joints [rad]."""
DOOR_LABELS = ("door", "rotation_door")
DRAWER_LABELS = ("drawer",)
URDF_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")


@dataclass
class UrdfGeom:
    name: str
    origin: np.ndarray
    """float64 [4, 4]: geometry frame in the link frame."""
    filename: Path
    scale: np.ndarray


@dataclass
class UrdfLink:
    name: str
    visuals: list[UrdfGeom] = field(default_factory=list)
    collisions: list[UrdfGeom] = field(default_factory=list)


@dataclass
class UrdfJoint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    """float64 [4, 4]: child link frame in the parent link frame at q = 0."""
    axis: np.ndarray
    """float64 [3]: unit axis in the joint (= child) frame."""
    lower: float
    upper: float


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


def _floats(text: str | None, n: int, default, where: str, scalar_ok: bool = False) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=np.float64)
    try:
        v = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: cannot parse numbers from {text!r}") from None
    if v.size == 1 and scalar_ok:
        v = np.repeat(v, 3)
    if v.size != n:
        raise ValueError(f"{where}: expected {n} numbers, got {text!r}")
    return v


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    return axis_angle_to_matrix([0, 0, 1], y) @ axis_angle_to_matrix([0, 1, 0], p) @ axis_angle_to_matrix([1, 0, 0], r)


def _origin(el, where: str) -> np.ndarray:
    T = np.eye(4)
    o = el.find("origin") if el is not None else None
    if o is not None:
        T[:3, :3] = _rpy_matrix(_floats(o.get("rpy"), 3, (0, 0, 0), f"{where} origin rpy"))
        T[:3, 3] = _floats(o.get("xyz"), 3, (0, 0, 0), f"{where} origin xyz")
    return T


def parse_urdf(urdf: Path) -> tuple[dict[str, UrdfLink], dict[str, UrdfJoint]]:
    """Links and joints of a PartNet-Mobility URDF; mesh file names are resolved next to it and must exist."""
    urdf = Path(urdf)
    if not urdf.is_file():
        raise FileNotFoundError(f"{urdf}: no such URDF file")
    try:
        root = ET.parse(urdf).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{urdf}: malformed URDF XML ({e})") from None
    if root.tag != "robot":
        raise ValueError(f"{urdf}: malformed URDF: root element is <{root.tag}>, expected <robot>")
    links: dict[str, UrdfLink] = {}
    for le in root.findall("link"):
        name = le.get("name")
        if not name:
            raise ValueError(f"{urdf}: malformed URDF: <link> without a name")
        if name in links:
            raise ValueError(f"{urdf}: malformed URDF: duplicate link {name!r}")
        link = UrdfLink(name)
        for kind in ("visual", "collision"):
            for i, ge in enumerate(le.findall(kind)):
                where = f"{urdf}: link {name!r} {kind} {i}"
                mesh = ge.find("geometry/mesh")
                if mesh is None:
                    continue  # primitive shapes are not used by PartNet-Mobility
                fn = mesh.get("filename")
                if not fn:
                    raise ValueError(f"{where}: <mesh> without a filename")
                fn = fn[len("package://") :] if fn.startswith("package://") else fn
                path = (urdf.parent / fn).resolve()
                if not path.is_file():
                    raise FileNotFoundError(f"{urdf}: link {name!r} references missing mesh file {path}")
                g = UrdfGeom(ge.get("name") or "", _origin(ge, where), path, _floats(mesh.get("scale"), 3, (1, 1, 1), f"{where} mesh scale", True))
                (link.visuals if kind == "visual" else link.collisions).append(g)
        links[name] = link
    joints: dict[str, UrdfJoint] = {}
    for je in root.findall("joint"):
        name, jt = je.get("name"), je.get("type")
        where = f"{urdf}: joint {name!r}"
        if not name:
            raise ValueError(f"{urdf}: malformed URDF: <joint> without a name")
        if jt not in URDF_JOINT_TYPES:
            raise ValueError(f"{where}: unknown joint type {jt!r}; expected one of {URDF_JOINT_TYPES}")
        pe, ce = je.find("parent"), je.find("child")
        if pe is None or ce is None or not pe.get("link") or not ce.get("link"):
            raise ValueError(f"{where}: missing <parent link=...> or <child link=...>")
        parent, child = pe.get("link"), ce.get("link")
        for ln in (parent, child):
            if ln not in links:
                raise ValueError(f"{where}: references unknown link {ln!r}")
        ae = je.find("axis")
        axis = _floats(ae.get("xyz") if ae is not None else None, 3, (1, 0, 0), f"{where} axis")
        if jt != "fixed":
            n = np.linalg.norm(axis)
            if n < 1e-9:
                raise ValueError(f"{where}: zero joint axis")
            axis = axis / n
        lim = je.find("limit")
        lo = hi = 0.0
        if jt in ("revolute", "prismatic"):
            if lim is None:
                raise ValueError(f"{where}: {jt} joint without <limit>")
            lo = float(_floats(lim.get("lower"), 1, (0.0,), f"{where} limit lower")[0])
            hi = float(_floats(lim.get("upper"), 1, (0.0,), f"{where} limit upper")[0])
        joints[name] = UrdfJoint(name, jt, parent, child, _origin(je, where), axis, lo, hi)
    children = [j.child for j in joints.values()]
    dup = {c for c in children if children.count(c) > 1}
    if dup:
        raise ValueError(f"{urdf}: malformed URDF: link(s) {sorted(dup)} have several parent joints")
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise ValueError(f"{urdf}: malformed URDF: expected one root link, found {roots}")
    return links, joints


def parse_semantics(path: Path) -> dict[str, tuple[str, str]]:
    """``semantics.txt`` -> {link name: (joint type e.g. 'hinge', label e.g. 'door')}."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such semantics file")
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 3:
            raise ValueError(f"{path}:{i}: expected 'link_name joint_type label', got {line.strip()!r}")
        out[tok[0]] = (tok[1], tok[2])
    return out


# --------------------------------------------------------------------------------------------
# Convex decomposition
# --------------------------------------------------------------------------------------------


def _is_convex(m, tol: float) -> bool:
    if not m.is_watertight or m.volume <= 1e-12:
        return False
    try:
        return m.volume / m.convex_hull.volume >= tol
    except Exception:
        return False


def _coacd(m, cap: int, threshold: float, seed: int) -> list:
    import coacd
    import trimesh

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int32)),
        threshold=threshold,
        max_convex_hull=cap,
        seed=seed,
    )
    return [trimesh.Trimesh(np.asarray(v), np.asarray(f)).convex_hull for v, f in parts]


def _merge_to(pieces: list, cap: int) -> list:
    """Merge the two pieces with the closest centroids (convex hull of both) until at most ``cap`` remain."""
    import trimesh

    pieces = list(pieces)
    while len(pieces) > cap:
        c = np.array([p.vertices.mean(axis=0) for p in pieces])
        d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.diag(np.full(len(c), np.inf))
        i, j = np.unravel_index(np.argmin(d), d.shape)
        merged = trimesh.Trimesh(np.vstack([pieces[i].vertices, pieces[j].vertices])).convex_hull
        pieces = [p for k, p in enumerate(pieces) if k not in (i, j)] + [merged]
    return pieces


def convex_decompose(mesh, max_pieces: int = 16, *, convex_tol: float = 0.97, threshold: float = 0.05, seed: int = 0) -> list:
    """Convex pieces (``trimesh.Trimesh`` hulls, same frame as ``mesh``) covering ``mesh``, at most ``max_pieces``.

    Connected components that are already convex (watertight, volume >= ``convex_tol`` x hull volume)
    become their hulls; the others go through CoACD (concavity ``threshold``, deterministic ``seed``).
    When there are too many components, CoACD runs on the whole mesh with ``max_convex_hull=max_pieces``.
    """
    import trimesh

    if max_pieces < 1:
        raise ValueError(f"max_pieces must be >= 1, got {max_pieces}")
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=True)
    if len(m.faces) == 0:
        return []
    comps = m.split(only_watertight=False)
    if 1 <= len(comps) <= max_pieces:
        convex = [c for c in comps if _is_convex(c, convex_tol)]
        rest = [c for c in comps if not _is_convex(c, convex_tol)]
        budget = max_pieces - len(convex)
        if not rest:
            return [c.convex_hull for c in convex]
        if budget >= len(rest):
            pieces = [c.convex_hull for c in convex] + _coacd(trimesh.util.concatenate(rest), budget, threshold, seed)
            if len(pieces) <= max_pieces:
                return pieces
    return _merge_to(_coacd(m, max_pieces, threshold, seed), max_pieces)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _load_mesh(path: Path, cache: dict):
    import trimesh

    if path not in cache:
        try:
            m = trimesh.load_mesh(str(path), process=False, skip_materials=True)
        except Exception as e:  # noqa: BLE001 - re-raised with the file name
            raise ValueError(f"{path}: cannot load mesh ({type(e).__name__}: {e})") from None
        if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
            raise ValueError(f"{path}: mesh file has no triangles")
        cache[path] = (np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64))
    return cache[path]


def _transform(T, v):
    return v @ T[:3, :3].T + T[:3, 3]


def _closed_q(j: UrdfJoint) -> float:
    return 0.0 if j.type in ("fixed", "continuous") else float(np.clip(0.0, j.lower, j.upper))


def _joint_motion(j: UrdfJoint, q: float) -> np.ndarray:
    T = np.eye(4)
    if j.type in ("revolute", "continuous"):
        T[:3, :3] = axis_angle_to_matrix(j.axis, q)
    elif j.type == "prismatic":
        T[:3, 3] = j.axis * q
    return T


def load_partnet(
    folder,
    *,
    scale: float = 0.7,
    joint: str | list[str] | None = None,
    category: str | None = None,
    y_up: bool | None = None,
    max_convex_pieces: int = 16,
) -> list[ArticulatedObject]:
    """One ArticulatedObject per door/drawer joint of the PartNet-Mobility object in ``folder``.

    ``joint``: only these joint names (each must be a revolute/continuous/prismatic joint);
    ``category``: 'door' or 'drawer' to keep one kind; ``y_up``: see module docstring (None = auto);
    ``max_convex_pieces``: cap on convex collision pieces per body. Returns [] when nothing matches.
    """
    import trimesh

    folder = Path(folder)
    urdf = folder / "mobility.urdf"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such PartNet-Mobility folder")
    if not urdf.is_file():
        raise FileNotFoundError(f"{folder}: no mobility.urdf in this folder")
    if category not in (None, "door", "drawer"):
        raise ValueError(f"load_partnet: unknown category {category!r}; expected 'door', 'drawer' or None")
    links, joints = parse_urdf(urdf)
    sem = parse_semantics(folder / "semantics.txt")
    child_joint = {j.child: j for j in joints.values()}
    root = next(n for n in links if n not in child_joint)
    kids: dict[str, list[str]] = {n: [] for n in links}
    for j in joints.values():
        kids[j.parent].append(j.child)

    def kind_of(j: UrdfJoint) -> str | None:
        label = sem.get(j.child, ("", ""))[1]
        if j.type in ("revolute", "continuous") and label in DOOR_LABELS:
            return "door"
        if j.type == "prismatic" and label in DRAWER_LABELS:
            return "drawer"
        return None

    if joint is not None:
        names = [joint] if isinstance(joint, str) else list(joint)
        for n in names:
            if n not in joints:
                raise ValueError(f"{urdf}: no joint named {n!r}; joints: {sorted(joints)}")
            if joints[n].type == "fixed":
                raise ValueError(f"{urdf}: joint {n!r} is fixed; expected a revolute, continuous or prismatic joint")
        targets = [joints[n] for n in names]
        kinds = {j.name: kind_of(j) or ("drawer" if j.type == "prismatic" else "door") for j in targets}
    else:
        targets = [j for j in joints.values() if kind_of(j)]
        kinds = {j.name: kind_of(j) for j in targets}
    if category is not None:
        targets = [j for j in targets if kinds[j.name] == category]
    if not targets:
        return []

    if y_up is None:
        y_up = not any(
            j.parent == root and j.type == "fixed" and np.allclose(j.origin[:3, :3], R_YUP_TO_ZUP, atol=1e-4)
            for j in joints.values()
        )
    R_fix = R_YUP_TO_ZUP if y_up else np.eye(3)

    # Closed-pose forward kinematics in the URDF root frame.
    T_root = {root: np.eye(4)}
    stack = [root]
    while stack:
        p = stack.pop()
        for c in kids[p]:
            j = child_joint[c]
            T_root[c] = T_root[p] @ j.origin @ _joint_motion(j, _closed_q(j))
            stack.append(c)
    if len(T_root) != len(links):
        raise ValueError(f"{urdf}: malformed URDF: links {sorted(set(links) - set(T_root))} are not connected to the root")

    cache: dict = {}

    def geoms(link: UrdfLink, kind: str):
        """[(name, float64 [V, 3] vertices in the object frame (before centring), int64 [F, 3] faces)]."""
        out = []
        gl = link.collisions if kind == "collision" and link.collisions else link.visuals
        for g in gl:
            v, f = _load_mesh(g.filename, cache)
            T = np.eye(4)
            T[:3, :3] = R_fix @ T_root[link.name][:3, :3]
            T[:3, 3] = scale * (R_fix @ T_root[link.name][:3, 3])
            G = g.origin.copy()
            G[:3, 3] *= scale
            out.append((g.name, _transform(T @ G, v * (g.scale * scale)), f))
        return out

    vis = {n: geoms(l, "visual") for n, l in links.items()}
    col = {n: geoms(l, "collision") for n, l in links.items()}
    all_v = [v for n in links for _, v, _ in vis[n]]
    if not all_v:
        raise ValueError(f"{urdf}: no mesh geometry in any link")
    all_v = np.vstack(all_v)
    lo, hi = all_v.min(axis=0), all_v.max(axis=0)
    offset = -np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])

    def subtree(n: str) -> list[str]:
        out, st = [], [n]
        while st:
            x = st.pop()
            out.append(x)
            st.extend(kids[x])
        return sorted(out)

    def concat(items, T_inv=None):
        if not items:
            return None
        vs, fs, k = [], [], 0
        for _, v, f in items:
            v = v + offset
            vs.append(v if T_inv is None else _transform(T_inv, v))
            fs.append(f + k)
            k += len(v)
        return trimesh.Trimesh(np.vstack(vs), np.vstack(fs), process=False)

    n_doors = sum(1 for j in joints.values() if kind_of(j) == "door")
    pid = folder.name
    objects = []
    for j in targets:
        moving_links = subtree(j.child)
        base_links = [n for n in sorted(links) if n not in moving_links]
        P = np.eye(4)
        P[:3, :3] = R_fix @ T_root[j.child][:3, :3]
        P[:3, 3] = scale * (R_fix @ T_root[j.child][:3, 3]) + offset
        P_inv = np.linalg.inv(P)
        P_inv[3] = (0, 0, 0, 1)
        mv_vis = concat([g for n in moving_links for g in vis[n]], P_inv)
        mv_col = concat([g for n in moving_links for g in col[n]], P_inv)
        b_vis = concat([g for n in base_links for g in vis[n]])
        b_col = concat([g for n in base_links for g in col[n]])
        if mv_vis is None or b_vis is None:
            raise ValueError(f"{urdf}: joint {j.name!r}: the {'moving part' if mv_vis is None else 'base'} has no mesh geometry")

        # Opening sign and range.
        q_c = _closed_q(j)
        axis_o = P[:3, :3] @ j.axis
        centroid_o = _transform(P, mv_vis.vertices).mean(axis=0)
        vel = np.cross(axis_o, centroid_o - P[:3, 3]) if j.type != "prismatic" else axis_o
        geo_sign = 1.0 if vel[0] <= 0.0 else -1.0
        if j.type == "continuous":
            sign, rng = geo_sign, CONTINUOUS_RANGE
        else:
            up, down = j.upper - q_c, q_c - j.lower
            sign = 1.0 if up > down + 1e-9 else -1.0 if down > up + 1e-9 else geo_sign
            rng = max(up, down) * (scale if j.type == "prismatic" else 1.0)
        if rng <= 1e-9:
            if joint is not None:
                raise ValueError(f"{urdf}: joint {j.name!r} has no range to open (limits {j.lower}, {j.upper})")
            import warnings

            warnings.warn(f"{urdf}: joint {j.name!r} has no range to open (limits {j.lower}, {j.upper}): skipped",
                          stacklevel=2)
            continue
        axis_p = sign * j.axis

        # Handle.
        groups = []
        for n in moving_links:
            if sem.get(n, ("", ""))[1] == "handle" and n != j.child:
                groups.append([v for _, v, _ in vis[n]])
            else:
                by_name: dict[str, list] = {}
                for gname, v, _ in vis[n]:
                    if gname.lower().startswith("handle"):
                        by_name.setdefault(gname, []).append(v)
                groups.extend(by_name.values())
        handle_c = handle_h = None
        handle_type = "none"
        if groups:
            boxes = []
            for g in groups:
                v = _transform(P_inv, np.vstack(g) + offset)
                boxes.append((0.5 * (v.min(0) + v.max(0)), 0.5 * (v.max(0) - v.min(0))))
            if j.type == "prismatic":
                score = [np.linalg.norm(h) for _, h in boxes]
            else:
                score = [np.linalg.norm(c - (c @ axis_p) * axis_p) for c, _ in boxes]
            handle_c, handle_h = boxes[int(np.argmax(score))]
            hs = np.sort(handle_h)
            handle_type = "bar" if hs[2] > 2.5 * max(hs[1], 1e-9) else "knob"

        kind = kinds[j.name]
        if kind == "door":
            hinge_side = "left" if P[1, 3] >= centroid_o[1] else "right"
            variant = ("door_" if n_doors <= 1 else "two_doors_") + hinge_side
        else:
            variant = "drawer_with_door" if n_doors else "drawer"
        base = Part(
            meshes=convex_decompose(b_col, max_convex_pieces),
            visual=b_vis,
        )
        moving = Part(meshes=convex_decompose(mv_col, max_convex_pieces), visual=mv_vis)
        name = f"partnet_{pid}_{j.name}"
        obj = ArticulatedObject(
            name=name,
            category=kind,
            base=base,
            moving=moving,
            joint_type="prismatic" if j.type == "prismatic" else "revolute",
            joint_axis_p=axis_p,
            part_pose_o=matrix_to_pose(P),
            joint_limits=(0.0, float(rng)),
            handle_center_p=handle_c,
            handle_half_extents=handle_h,
            handle_type=handle_type,
            variant=variant,
            source=f"partnet:{pid}:{j.name}",
            seed=None,
            extra={
                "partnet_id": pid,
                "joint": j.name,
                "urdf_joint_type": j.type,
                "closed_q_urdf": q_c,
                "open_sign": sign,
                "scale": float(scale),
                "y_up": bool(y_up),
                "frozen_joints": {k.name: _closed_q(k) for k in joints.values() if k.type != "fixed" and k.name != j.name},
            },
        )
        objects.append(obj)
    return objects


def main(argv=None):
    import argparse

    from .usd_io import write_object_usd

    ap = argparse.ArgumentParser(description="Convert PartNet-Mobility folders to warp-afford .usda objects")
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--category", choices=["door", "drawer"], default=None)
    ap.add_argument("--scale", type=float, default=0.7)
    ap.add_argument("--max-convex-pieces", type=int, default=16)
    a = ap.parse_args(argv)
    for f in a.folders:
        for obj in load_partnet(f, scale=a.scale, category=a.category, max_convex_pieces=a.max_convex_pieces):
            p = write_object_usd(obj, a.out / obj.category / f"{obj.name}.usda")
            print(f"{obj.name}: {obj.variant}, {len(obj.base.meshes)}+{len(obj.moving.meshes)} convex pieces -> {p}")


if __name__ == "__main__":
    main()
