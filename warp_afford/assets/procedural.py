"""Seeded procedural cabinets: the project's stand-in for PartNet-Mobility storage furniture.

Families (``FAMILIES``, a registry of small generator functions, see ``register_family``):

- ``door_left``        one door hinged on its left edge as seen from the robot (the +y edge)
- ``door_right``       one door hinged on its right edge (the -y edge)
- ``two_doors``        two doors; the target (left or right, param ``target``) moves, the other is
                       frozen into the base; variants ``two_doors_left`` / ``two_doors_right``
- ``drawer``           one or two stacked drawers, no door; the target drawer moves, the other front
                       is frozen into the base
- ``drawer_with_door`` a drawer (target) above or below a door frozen into the base

Geometry is boxes only (``Box``, axis-aligned in the body frames). Frames follow ``spec``: object
frame z up, origin at the bottom centre of the closed object's bounding box, front faces -x.

- Door part frame: origin on the hinge line at the bottom of the door, axes parallel to the object
  frame; the door panel lies at x in [-door_thickness, 0] (in front of the hinge), the handle in
  front of the panel (further -x). ``joint_axis_p`` is (0, 0, -1) for a door hinged on its left
  (+y) edge and (0, 0, +1) for one hinged on its right (-y) edge, so +q swings the free edge to -x.
- Drawer part frame: origin at the bottom centre of the back face of the drawer front panel, axes
  parallel to the object frame; ``joint_axis_p`` = (-1, 0, 0).

Fronts overlay the carcass with a gap ``GAP`` in x; drawer boxes keep ``GAP`` to every wall; doors
hinge at the back outer corner of the panel, so over the whole range (0, <= 2 rad) a door never
enters the carcass. All sampled dimensions are rounded to 0.1 mm; every generator consumes the same
random draws whatever the overrides, so overriding one parameter never changes the others.

MuJoCo multi-world topology: every object of one joint type has exactly ``BASE_BOX_SLOTS[jt]`` base
boxes and ``PART_BOX_SLOTS[jt]`` moving boxes (unused slots padded by ``pad_boxes``: tiny boxes at
the centre of the body's first box, hidden inside it; they come last, their counts are in
``extra["pad"]``). ``Part.visual`` is set to the union of the real (non-padding) boxes so that point
sampling never sees the hidden padding.

Adding a family (stapler, pot lid, chair, table, pick objects, ...): write
``@register_family("name", category, joint_type)`` ``def _name(s: Sampler) -> Build`` and, if the
family uses boxes, give its joint type a slot count; ``generate`` does the rest.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .spec import ArticulatedObject, Box, Part, pad_count

GAP = 0.003
"""Clearance between the moving part and the base [m] (front gap, drawer side/top/bottom gaps)."""
PAD_HALF_EXTENT = 0.002
"""Half extent of a padding box [m]."""
BASE_BOX_SLOTS = {"revolute": 11, "prismatic": 11}
"""Number of boxes in ``base`` for every procedural object of a joint type (door: revolute, drawer: prismatic)."""
PART_BOX_SLOTS = {"revolute": 4, "prismatic": 8}
"""Number of boxes in ``moving`` for every procedural object of a joint type."""
DENSITY_BASE = 500.0
"""Density of the (fixed) base [kg/m^3]."""
DENSITY_MOVING = 600.0
"""Density of doors and drawers (MDF-like) [kg/m^3]."""
HANDLE_TYPES = ("bar", "loop", "knob")


# --------------------------------------------------------------------------------------------
# Sampling with overrides
# --------------------------------------------------------------------------------------------


def _as_bool(v) -> bool:
    """An override of a yes/no parameter: a bool, 0 / 1 or 'true' / 'false' (bool('False') would be True)."""
    if isinstance(v, (bool, np.bool_)) or v in (0, 1):
        return bool(v)
    if isinstance(v, str) and v.strip().lower() in ("true", "false", "1", "0", "yes", "no"):
        return v.strip().lower() in ("true", "1", "yes")
    raise ValueError(f"override {v!r} is not a yes/no value (true / false)")


class Sampler:
    """Named random draws with optional overrides; records every value in ``values``.

    Every call consumes its random draw even when overridden, so overrides never shift the other
    parameters. Floats are rounded to ``decimals`` (0.1 mm for lengths in metres).
    """

    def __init__(self, rng: np.random.Generator, overrides: dict | None = None, family: str = ""):
        self.rng = rng
        self.overrides = dict(overrides or {})
        self.family = family
        self.values: dict = {}

    def uniform(self, name: str, lo: float, hi: float, decimals: int = 4) -> float:
        x = float(np.round(self.rng.uniform(lo, hi), decimals))
        return self._take(name, x, float)

    def choice(self, name: str, options, p=None):
        options = list(options)
        x = options[int(self.rng.choice(len(options), p=p))]
        value = self._take(name, x, _as_bool if isinstance(x, bool) else type(x))
        if value not in options:
            raise ValueError(f"Family {self.family!r}: parameter {name}={value!r} is not one of {options}")
        return value

    def _take(self, name: str, x, cast):
        if name in self.values:
            raise ValueError(f"Family {self.family!r}: parameter {name!r} drawn twice")
        if name in self.overrides:
            x = cast(self.overrides.pop(name))
        self.values[name] = x
        return x

    def finish(self):
        if self.overrides:
            raise ValueError(
                f"Family {self.family!r}: unknown parameter(s) {sorted(self.overrides)}; known: {sorted(self.values)}"
            )


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------


@dataclass
class Build:
    """What a family generator returns, in its own *build frame* (any z-up, front -x frame: ``generate``
    re-centres it onto the object frame)."""

    variant: str
    category: str
    base_boxes: list[Box]
    """Base boxes, build frame."""
    moving_boxes: list[Box]
    """Moving-part boxes, part frame."""
    joint_type: str
    joint_axis_p: np.ndarray
    part_pos_b: np.ndarray
    """float64 [3]: part-frame origin in the build frame at q = 0 (part axes = build axes)."""
    upper: float
    handle_center_p: np.ndarray | None = None
    handle_half_extents: np.ndarray | None = None
    handle_type: str = "none"
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Family:
    name: str
    category: str
    joint_type: str
    build: Callable[[Sampler], Build]


FAMILIES: dict[str, Family] = {}
"""Registry: family name -> Family(name, category, joint_type, build)."""

SET_MIX: dict[str, list[tuple[str, dict]]] = {
    "door": [("door_left", {}), ("door_right", {}), ("two_doors", {"target": "left"}), ("two_doors", {"target": "right"})],
    "drawer": [("drawer", {}), ("drawer_with_door", {})],
}
"""Per category, the (family, overrides) cycle of ``generate_set`` (the paper's sub-categories)."""


def register_family(name: str, category: str, joint_type: str):
    """Decorator registering ``build(s: Sampler) -> Build`` as family ``name``."""

    def deco(fn):
        if name in FAMILIES:
            raise ValueError(f"Family {name!r} registered twice")
        FAMILIES[name] = Family(name, category, joint_type, fn)
        return fn

    return deco


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def generate(family: str, seed: int, **overrides) -> ArticulatedObject:
    """Deterministic object of ``family`` from ``seed`` (same seed, same overrides -> bit-identical object).

    ``overrides`` fix named parameters (e.g. ``width=0.6``, ``handle_type="bar"``, ``target="left"``);
    the sampled parameters are recorded in ``extra["params"]``.
    """
    if family not in FAMILIES:
        raise ValueError(f"Unknown family {family!r}; known: {sorted(FAMILIES)}")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"Seed must be >= 0, got {seed}")
    fam = FAMILIES[family]
    rng = np.random.default_rng([seed, zlib.crc32(family.encode())])
    s = Sampler(rng, overrides, family)
    b = fam.build(s)
    s.finish()

    # Re-centre: origin at the bottom centre of the closed object's bounding box.
    corners = [_box_lo_hi(x) for x in b.base_boxes] + [_box_lo_hi(x, b.part_pos_b) for x in b.moving_boxes]
    lo = np.min([c[0] for c in corners], axis=0)
    hi = np.max([c[1] for c in corners], axis=0)
    shift = -np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    base_boxes = [Box(x.center + shift, x.half_extents, x.quat_xyzw) for x in b.base_boxes]
    part_pos_o = b.part_pos_b + shift

    base = Part(boxes=base_boxes, density=DENSITY_BASE)
    moving = Part(boxes=list(b.moving_boxes), density=DENSITY_MOVING)
    base.visual = Part(boxes=list(base.boxes)).surface_mesh()
    moving.visual = Part(boxes=list(moving.boxes)).surface_mesh()
    n_base, n_moving = len(base.boxes), len(moving.boxes)
    if b.joint_type in BASE_BOX_SLOTS:
        pad_boxes(base, BASE_BOX_SLOTS[b.joint_type])
        pad_boxes(moving, PART_BOX_SLOTS[b.joint_type])
    extra = dict(b.extra)
    extra.update(
        family=family,
        params=dict(s.values),
        pad={"base": len(base.boxes) - n_base, "moving": len(moving.boxes) - n_moving},
    )
    return ArticulatedObject(
        name=f"{b.variant}_{seed}",
        category=b.category,
        base=base,
        moving=moving,
        joint_type=b.joint_type,
        joint_axis_p=b.joint_axis_p,
        part_pose_o=np.concatenate([part_pos_o, [0.0, 0.0, 0.0, 1.0]]),
        joint_limits=(0.0, float(b.upper)),
        handle_center_p=b.handle_center_p,
        handle_half_extents=b.handle_half_extents,
        handle_type=b.handle_type,
        variant=b.variant,
        source="procedural",
        seed=seed,
        extra=extra,
    )


def generate_set(category: str, count: int, seed: int) -> list[ArticulatedObject]:
    """``count`` objects of ``category`` cycling through ``SET_MIX[category]`` (balanced sub-categories);
    object ``i`` uses seed ``seed * 10000 + i``."""
    if category not in SET_MIX:
        raise ValueError(f"Unknown category {category!r} for generate_set; known: {sorted(SET_MIX)}")
    if not 0 <= count <= 10000:
        raise ValueError(f"count must be in [0, 10000], got {count}")
    mix = SET_MIX[category]
    return [generate(mix[i % len(mix)][0], seed * 10000 + i, **mix[i % len(mix)][1]) for i in range(count)]


def pad_boxes(part: Part, n: int) -> Part:
    """Append tiny boxes (half extents ``PAD_HALF_EXTENT``) at the centre of ``part.boxes[0]`` (hidden
    inside it) until ``part`` has ``n`` boxes; returns ``part`` (modified in place)."""
    if pad_count(len(part.boxes), n, "boxes") == 0:
        return part
    first = part.boxes[0]
    if np.any(first.half_extents <= PAD_HALF_EXTENT):
        raise ValueError(
            f"First box half extents {first.half_extents.tolist()} too small to hide padding of {PAD_HALF_EXTENT} m"
        )
    while len(part.boxes) < n:
        part.boxes.append(Box(first.center.copy(), np.full(3, PAD_HALF_EXTENT), first.quat_xyzw.copy()))
    return part


# --------------------------------------------------------------------------------------------
# Geometry helpers (build frame: z up, front -x)
# --------------------------------------------------------------------------------------------


def _box(lo, hi) -> Box:
    """Axis-aligned box from its min and max corners."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return Box(0.5 * (lo + hi), 0.5 * (hi - lo))


def _box_lo_hi(b: Box, offset=(0.0, 0.0, 0.0)):
    """(min, max) corners of an axis-aligned box shifted by ``offset``."""
    c = b.center + np.asarray(offset, dtype=np.float64)
    return c - b.half_extents, c + b.half_extents


def _shifted(boxes: list[Box], offset) -> list[Box]:
    off = np.asarray(offset, dtype=np.float64)
    return [Box(b.center + off, b.half_extents, b.quat_xyzw) for b in boxes]


@dataclass
class Carcass:
    """An open-front box cabinet, build frame: front plane x = 0, back at x = D, y centred, floor z = 0."""

    W: float
    D: float
    H: float
    t: float
    zb: float
    """Height of the bottom panel's underside (plinth height, 0 without plinth) [m]."""
    boxes: list[Box]

    @property
    def y_in(self) -> float:
        """Half width of the interior [m]."""
        return 0.5 * self.W - self.t

    @property
    def z_in(self) -> tuple[float, float]:
        """Interior z range [m]."""
        return self.zb + self.t, self.H - self.t


def _carcass(s: Sampler, width, depth, height) -> Carcass:
    """Bottom (first box: hides the padding), top, sides, back and an optional recessed plinth."""
    W = s.uniform("width", *width)
    D = s.uniform("depth", *depth)
    H = s.uniform("height", *height)
    t = s.uniform("wall", 0.01, 0.025)
    plinth = s.choice("plinth", [False, True], p=[0.6, 0.4])
    plinth_h = s.uniform("plinth_height", 0.04, 0.1)
    setback = s.uniform("plinth_setback", 0.02, 0.06)
    zb = plinth_h if plinth else 0.0
    yi = 0.5 * W - t
    boxes = [
        _box((0.0, -yi, zb), (D, yi, zb + t)),  # bottom
        _box((0.0, -yi, H - t), (D, yi, H)),  # top
        _box((0.0, yi, 0.0), (D, 0.5 * W, H)),  # left side (+y)
        _box((0.0, -0.5 * W, 0.0), (D, -yi, H)),  # right side (-y)
        _box((D - t, -yi, zb + t), (D, yi, H - t)),  # back
    ]
    if plinth:
        boxes.append(_box((setback, -yi, 0.0), (setback + t, yi, zb)))
    return Carcass(W, D, H, t, zb, boxes)


@dataclass
class HandleDesign:
    kind: str
    orient: str
    length: float
    """Grip length (bar, loop) or head size (knob) [m]."""
    standoff: float
    thick: float
    post: float
    inset: float


def _sample_handle(s: Sampler, kinds_p, vertical_p: float, len_range) -> HandleDesign:
    kind = s.choice("handle_type", list(HANDLE_TYPES), p=kinds_p)
    orient = s.choice("handle_orient", ["vertical", "horizontal"], p=[vertical_p, 1.0 - vertical_p])
    length = s.uniform("handle_length", *len_range)
    knob = s.uniform("knob_size", 0.025, 0.04)
    standoff = s.uniform("handle_standoff", 0.03, 0.045)
    thick = s.uniform("handle_thickness", 0.012, 0.02)
    post = s.uniform("handle_post", 0.008, 0.012)
    inset = s.uniform("handle_inset", 0.01, 0.03)
    if kind == "knob":
        return HandleDesign(kind, orient, knob, standoff - 0.01, max(thick, 0.015), post, 0.0)
    if kind == "loop":
        return HandleDesign(kind, orient, min(length, 0.16), standoff, thick, thick, 0.5 * thick)
    return HandleDesign(kind, orient, length, standoff, thick, min(post, thick), inset)


def _handle_extent(h: HandleDesign) -> tuple[float, float]:
    """Half extents of the handle footprint on its mounting face, (along y, along z) [m]."""
    if h.kind == "knob":
        return 0.5 * h.length, 0.5 * h.length
    along, across = 0.5 * h.length, 0.5 * h.thick
    return (across, along) if h.orient == "vertical" else (along, across)


def _handle_boxes(h: HandleDesign, mount) -> tuple[list[Box], np.ndarray, np.ndarray]:
    """Handle boxes on a face x = mount[0] facing -x, centred at (mount[1], mount[2]).

    Returns (boxes, grip centre float64 [3], grip half extents float64 [3]), all in the body frame.
    """
    m = np.asarray(mount, dtype=np.float64)
    if h.kind == "knob":
        stem = Box(m + (-0.5 * h.standoff, 0.0, 0.0), (0.5 * h.standoff, 0.5 * h.post, 0.5 * h.post))
        c = m + (-h.standoff - 0.5 * h.thick, 0.0, 0.0)
        head = Box(c, (0.5 * h.thick, 0.5 * h.length, 0.5 * h.length))
        return [stem, head], c, head.half_extents.copy()
    ax = 2 if h.orient == "vertical" else 1
    c = m + (-h.standoff - 0.5 * h.thick, 0.0, 0.0)
    half = np.full(3, 0.5 * h.thick)
    half[ax] = 0.5 * h.length
    grip = Box(c, half)
    boxes = [grip]
    inset = min(h.inset, 0.25 * h.length)
    for sign in (1.0, -1.0):
        pc = m + (-0.5 * h.standoff, 0.0, 0.0)
        pc[ax] += sign * (0.5 * h.length - inset)
        boxes.append(Box(pc, (0.5 * h.standoff, 0.5 * h.post, 0.5 * h.post)))
    return boxes, c, half.copy()


def _clamp(x: float, lo: float, hi: float) -> float:
    return float(min(max(x, lo), hi)) if lo <= hi else 0.5 * (lo + hi)


def _door_handle_mount(h: HandleDesign, s: Sampler, prefix: str, free_y: float, inward: float, z0: float, z1: float, t_front: float):
    """Mount point (x, y, z) for a door handle: ``free_y`` is the free edge, ``inward`` (+-1) points from
    the free edge into the door; the handle stays 1 cm inside the door's y/z extent."""
    hy, hz = _handle_extent(h)
    off = s.uniform(f"{prefix}edge_offset", 0.03, 0.08)
    zf = s.uniform(f"{prefix}height_frac", 0.3, 0.7)
    off = max(off, hy + 0.01)
    z = _clamp(z0 + zf * (z1 - z0), z0 + hz + 0.01, z1 - hz - 0.01)
    return np.array([-t_front, free_y + inward * off, z])


# --------------------------------------------------------------------------------------------
# Door families
# --------------------------------------------------------------------------------------------


def _door_cabinet(s: Sampler, n_doors: int, target: str | None) -> Build:
    """Door cabinet; ``target`` 'left' (hinge on +y edge) or 'right' (hinge on -y edge)."""
    car = _carcass(s, (0.55, 0.9) if n_doors == 2 else (0.35, 0.9), (0.3, 0.6), (0.4, 1.0))
    shelf = s.choice("shelf", [False, True])
    shelf_frac = s.uniform("shelf_height", 0.35, 0.65)
    td = s.uniform("door_thickness", 0.015, 0.025)
    upper = s.uniform("upper_limit", 1.57, 2.0)
    h = _sample_handle(s, [0.45, 0.35, 0.2], 0.7, (0.08, 0.3))
    if target is None:
        target = s.choice("target", ["left", "right"])
    W, D, t = car.W, car.D, car.t
    base = list(car.boxes)
    zi0, zi1 = car.z_in
    if shelf and zi1 - zi0 > 0.3:
        zs = zi0 + shelf_frac * (zi1 - zi0)
        base.append(_box((0.01, -car.y_in, zs - 0.5 * t), (D - t, car.y_in, zs + 0.5 * t)))

    z0, z1 = car.zb + GAP, car.H
    wd = W if n_doors == 1 else 0.5 * (W - GAP)
    hd = z1 - z0
    h.length = min(h.length, 0.5 * hd if h.orient == "vertical" else 0.4 * wd)

    def door(side: str, prefix: str):
        """Door panel + handle in its part frame (hinge at origin), hinge position in the build frame."""
        sgn = 1.0 if side == "left" else -1.0  # hinge edge at y = sgn * W / 2; the door extends -sgn
        panel = _box((-td, min(0.0, -sgn * wd), 0.0), (0.0, max(0.0, -sgn * wd), hd))
        mount = _door_handle_mount(h, s, prefix, -sgn * wd, sgn, 0.0, hd, td)
        hb, gc, gh = _handle_boxes(h, mount)
        return [panel] + hb, gc, gh, np.array([-GAP, sgn * 0.5 * W, z0]), sgn

    moving, gc, gh, hinge_b, sgn = door(target, "handle_")
    if n_doors == 2:
        other = "right" if target == "left" else "left"
        fb, _, _, fhinge, _ = door(other, "frozen_handle_")
        base += _shifted(fb, fhinge)
    variant = ("door_" if n_doors == 1 else "two_doors_") + target
    return Build(
        variant=variant,
        category="door",
        base_boxes=base,
        moving_boxes=moving,
        joint_type="revolute",
        joint_axis_p=np.array([0.0, 0.0, -sgn]),
        part_pos_b=hinge_b,
        upper=upper,
        handle_center_p=gc,
        handle_half_extents=gh,
        handle_type=h.kind,
        extra={"handle_orient": h.orient, "hinge": target},
    )


@register_family("door_left", "door", "revolute")
def _door_left(s: Sampler) -> Build:
    return _door_cabinet(s, 1, "left")


@register_family("door_right", "door", "revolute")
def _door_right(s: Sampler) -> Build:
    return _door_cabinet(s, 1, "right")


@register_family("two_doors", "door", "revolute")
def _two_doors(s: Sampler) -> Build:
    return _door_cabinet(s, 2, None)


# --------------------------------------------------------------------------------------------
# Drawer families
# --------------------------------------------------------------------------------------------


def _drawer_cabinet(s: Sampler, with_door: bool) -> Build:
    if with_door:
        n_comp, height = 2, (0.55, 1.0)
    else:
        n_comp = s.choice("drawers", [1, 2])
        height = (0.35, 0.55) if n_comp == 1 else (0.5, 0.9)
    car = _carcass(s, (0.35, 0.9), (0.3, 0.6), height)
    tf = s.uniform("front_thickness", 0.015, 0.025)
    tw = s.uniform("drawer_wall", 0.008, 0.015)
    side_frac = s.uniform("drawer_side_frac", 0.55, 0.9)
    depth_frac = s.uniform("drawer_depth_frac", 0.85, 0.97)
    travel_frac = s.uniform("travel_frac", 0.6, 0.8)
    split_frac = s.uniform("split_frac", 0.4, 0.6)
    drawer_h = s.uniform("drawer_height", 0.12, 0.25)
    target = s.choice("target", ["top", "bottom"], p=[0.75, 0.25] if with_door else [0.5, 0.5])
    hinge = s.choice("frozen_hinge", ["left", "right"])
    h = _sample_handle(s, [0.45, 0.3, 0.25], 0.2, (0.08, 0.35))
    y_off_frac = s.uniform("handle_y_frac", -0.15, 0.15)
    z_frac = s.uniform("handle_z_frac", 0.35, 0.65)
    W, D, t = car.W, car.D, car.t
    yi = car.y_in
    base = list(car.boxes)
    zi0, zi1 = car.z_in
    if n_comp == 1:
        comps = {"top": (zi0, zi1)}
        fronts = {"top": (car.zb + GAP, car.H)}
        target = "top"
    else:
        if with_door:
            hc = min(drawer_h, 0.4 * (zi1 - zi0))
            zd = zi1 - hc - 0.5 * t if target == "top" else zi0 + hc + 0.5 * t
        else:
            zd = zi0 + split_frac * (zi1 - zi0)
        base.append(_box((0.0, -yi, zd - 0.5 * t), (D - t, yi, zd + 0.5 * t)))  # divider
        comps = {"top": (zd + 0.5 * t, zi1), "bottom": (zi0, zd - 0.5 * t)}
        fronts = {"top": (zd + 0.5 * GAP, car.H), "bottom": (car.zb + GAP, zd - 0.5 * GAP)}

    # Target drawer: part frame origin at the bottom centre of the front panel's back face.
    f0, f1 = fronts[target]
    c0, c1 = comps[target]
    hf = f1 - f0
    origin_b = np.array([-GAP, 0.0, f0])
    d_box = depth_frac * (D - t)  # back of the box stays >= 3 % of the depth off the back wall
    hs = side_frac * (c1 - c0 - 2.0 * GAP)
    ys = yi - GAP  # outer y of the drawer sides
    zb0 = c0 + GAP - f0  # drawer box bottom, part frame
    xb = d_box  # drawer box back, part frame (the box starts at the front panel's back face, x = 0)
    moving = [
        _box((-tf, -0.5 * W, 0.0), (0.0, 0.5 * W, hf)),  # front panel (first box: hides the padding)
        _box((0.0, -ys + tw, zb0), (xb - tw, ys - tw, zb0 + tw)),  # bottom
        _box((0.0, ys - tw, zb0), (xb, ys, zb0 + hs)),  # left side
        _box((0.0, -ys, zb0), (xb, -ys + tw, zb0 + hs)),  # right side
        _box((xb - tw, -ys + tw, zb0), (xb, ys - tw, zb0 + hs)),  # back
    ]
    h.orient = "horizontal" if h.kind != "knob" and h.orient == "vertical" and 0.5 * hf < 0.1 else h.orient
    h.length = min(h.length, 0.6 * W if h.orient == "horizontal" else 0.6 * hf)

    def drawer_mount(hf_):
        hy, hz = _handle_extent(h)
        y = _clamp(y_off_frac * W, -0.5 * W + hy + 0.01, 0.5 * W - hy - 0.01)
        z = _clamp(z_frac * hf_, hz + 0.01, hf_ - hz - 0.01)
        return np.array([-tf, y, z])

    hb, gc, gh = _handle_boxes(h, drawer_mount(hf))
    moving += hb

    if n_comp == 2:
        other = "bottom" if target == "top" else "top"
        g0, g1 = fronts[other]
        if with_door:  # frozen door over the other compartment, hinged on `hinge`
            sgn = 1.0 if hinge == "left" else -1.0
            panel = _box((-GAP - tf, -0.5 * W, g0), (-GAP, 0.5 * W, g1))
            h_d = HandleDesign(h.kind, "vertical" if h.kind != "knob" else h.orient, h.length, h.standoff, h.thick, h.post, h.inset)
            h_d.length = min(h_d.length, 0.5 * (g1 - g0)) if h_d.kind != "knob" else h_d.length
            mount = _door_handle_mount(h_d, s, "frozen_handle_", -sgn * 0.5 * W, sgn, g0, g1, GAP + tf)
            fb, _, _ = _handle_boxes(h_d, mount)
        else:  # frozen drawer front
            panel = _box((-GAP - tf, -0.5 * W, g0), (-GAP, 0.5 * W, g1))
            m = drawer_mount(g1 - g0)
            fb, _, _ = _handle_boxes(h, m + (-GAP, 0.0, g0))
        base += [panel] + fb

    return Build(
        variant="drawer_with_door" if with_door else "drawer",
        category="drawer",
        base_boxes=base,
        moving_boxes=moving,
        joint_type="prismatic",
        joint_axis_p=np.array([-1.0, 0.0, 0.0]),
        part_pos_b=origin_b,
        upper=travel_frac * d_box,
        handle_center_p=gc,
        handle_half_extents=gh,
        handle_type=h.kind,
        extra={"handle_orient": h.orient, "drawer_position": target, "drawers": n_comp - int(with_door)},
    )


@register_family("drawer", "drawer", "prismatic")
def _drawer(s: Sampler) -> Build:
    return _drawer_cabinet(s, with_door=False)


@register_family("drawer_with_door", "drawer", "prismatic")
def _drawer_with_door(s: Sampler) -> Build:
    return _drawer_cabinet(s, with_door=True)
