"""Franka Panda on RLAfford's 2-DoF x/y sliding base, imported from example-robot-data.

Layout of one robot (local indices inside its world, in this order):

- joints/DoFs: ``slide_x``, ``slide_y`` (prismatic, +-0.3 m, only with ``slider_base=True``),
  ``panda_joint1..7`` (revolute), ``panda_finger_joint1..2`` (prismatic, 0..0.04 m):
  11 DoF with the slider base, 9 without.
- bodies: slider carriages (2, slider base only), ``panda_link0..7`` (link7 carries the merged
  link8/hand/tcp frames and the hand collision mesh), left and right finger.

Control (RLAfford): the first ``num_dof - 2`` DoFs are position-driven (PD stiffness 400,
damping 40) from accumulated delta targets; the two fingers are effort-driven
(``effort = a * finger_effort``), each finger on its own action (the URDF's mimic coupling is
removed so the two finger actions stay independent).

The hand tip (grasp centre between the fingertips) is the URDF's ``panda_hand_tcp`` frame,
``HAND_TIP_IN_LINK7`` metres along link7's z axis.
"""

from __future__ import annotations

import copy
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")

#: link7 -> link8 (0.107 m along z) -> hand (rotated -45 deg about z) -> tcp (0.1034 m along z).
HAND_TIP_IN_LINK7 = (0.0, 0.0, 0.107 + 0.1034)
#: Rotation of the hand frame in link7 (-45 deg about z), quaternion (x, y, z, w).
HAND_QUAT_IN_LINK7 = (0.0, 0.0, float(np.sin(-np.pi / 8)), float(np.cos(-np.pi / 8)))

#: A neutral arm pose: hand tip 0.59 m in front of the mount at 0.53 m height, pointing forward and 45 deg down; joints well inside their limits.
DEFAULT_ARM_Q = (0.0, -0.3, 0.0, -2.2, 0.0, 2.7, 0.785)


def find_panda_urdf() -> Path:
    """Locate example-robot-data's ``panda.urdf`` through the ``sys.path`` entries (cmeel prefix)."""
    tried = []
    for entry in sys.path:
        root = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots" / "panda_description"
        tried.append(str(root))
        urdf = root / "urdf" / "panda.urdf"
        if urdf.is_file():
            return urdf
    raise FileNotFoundError(
        "Franka description not found: no cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf "
        "on sys.path. Install it with `pip install example-robot-data`."
    )


@dataclass
class RobotCfg:
    """Franka options (SI units)."""

    slider_base: bool = True
    """Mount the arm on a 2-DoF x/y sliding base (RLAfford); False gives the fixed-base 9-DoF arm."""
    base_range: float = 0.3
    """Slider travel either side of the mount [m]."""
    stiffness: float = 400.0
    """PD stiffness of the position-driven joints [N/m or N m/rad]."""
    damping: float = 40.0
    """PD damping of the position-driven joints [N s/m or N m s/rad]."""
    base_effort: float = 400.0
    """Effort limit of each slider joint [N]."""
    finger_effort: float = 20.0
    """Maximum finger effort [N]: finger action a in [-1, 1] applies a * finger_effort."""
    armature: float = 0.1
    """Armature of the arm joints [kg m^2]."""
    finger_armature: float = 0.05
    finger_damping: float = 100.0
    """Finger joint damping [N s/m]: bounds the finger speed to about finger_effort / finger_damping."""
    contact_gap: float = 0.01
    gravity_compensation: bool = True
    """Cancel gravity on the robot's bodies (MuJoCo gravcomp; Isaac Gym's disable_gravity in RLAfford)."""
    """Contact detection gap of the robot's shapes [m]."""
    arm_q: tuple = DEFAULT_ARM_Q
    """Arm joint start values [rad]."""
    finger_q: float = 0.04
    """Finger start opening per finger [m]."""
    urdf_path: str | None = None
    """Override the URDF location (default: example-robot-data's panda.urdf)."""


@dataclass
class RobotLayout:
    """Indices of one robot inside its world (local to the world, 0-based)."""

    num_dof: int
    """DoFs of the robot (11 with slider base, 9 without)."""
    num_pd: int
    """Position-driven DoFs (the first ``num_pd``)."""
    dof_start: int
    """First DoF of the robot in the world's DoF range."""
    body_start: int
    body_count: int
    hand_body: int
    """Local body index of link7 (carries the hand)."""
    finger_bodies: tuple[int, int]
    link_bodies: list[int] = field(default_factory=list)
    dof_lower: np.ndarray | None = None
    """float32 [num_dof]: joint lower limits."""
    dof_upper: np.ndarray | None = None
    """float32 [num_dof]: joint upper limits."""
    q_start: np.ndarray | None = None
    """float32 [num_dof]: start joint values."""
    mount_pos_world: np.ndarray | None = None
    """float64 [3]: the mount (slider origin) in the world frame."""


def _panda_urdf_text(cfg: RobotCfg) -> tuple[str, list[str]]:
    path = Path(cfg.urdf_path) if cfg.urdf_path else find_panda_urdf()
    if not path.is_file():
        raise FileNotFoundError(f"URDF not found: {path}")
    text = path.read_text()
    if "<robot" not in text:
        raise ValueError(f"Malformed URDF {path}: no <robot> element")
    # Independent finger actions: drop the mimic coupling of finger 2.
    text = re.sub(r"<mimic[^>]*/>", "", text)
    share = path.parents[4]  # .../share (holds example-robot-data/...)
    return text, [str(share), str(path.parent)]


def franka_builder(cfg: RobotCfg | None = None):
    """A ``newton.ModelBuilder`` holding one Franka (with the optional slider base) at the origin.

    Build it once and copy it into every world with ``builder.add_builder(tpl, xform=mount)``:
    the URDF is parsed once, and collapsing its fixed joints (link8, hand, tcp into link7) stays
    local to the template (``collapse_fixed_joints`` acts on a whole builder).

    The URDF and its meshes are parsed once per process and settings (``_TEMPLATES``; about 6 s on a
    CPU core, most of it the visual meshes); every call returns its own deep copy.

    Returns:
        (template builder, layout with local indices: body_start = dof_start = 0).
    """
    cfg = cfg or RobotCfg()
    text, package_dirs = _panda_urdf_text(cfg)
    key = (repr(cfg), text, tuple(package_dirs))
    if key not in _TEMPLATES:
        _TEMPLATES[key] = _build_franka(cfg, text, package_dirs)
    builder, layout = _TEMPLATES[key]
    return copy.deepcopy(builder), copy.deepcopy(layout)


_TEMPLATES: dict = {}
"""Parsed Franka templates of this process: (RobotCfg repr, URDF text, package dirs) -> (builder, layout)."""


def _build_franka(cfg: RobotCfg, text: str, package_dirs: list[str]):
    import newton

    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    builder.rigid_gap = cfg.contact_gap

    parent = -1
    if cfg.slider_base:
        inertia = wp.mat33(np.eye(3) * 1e-2)
        link_x = builder.add_link(mass=2.0, inertia=inertia, label="slider_x")
        jx = builder.add_joint_prismatic(
            -1, link_x, parent_xform=wp.transform_identity(), child_xform=wp.transform_identity(), axis=(1.0, 0.0, 0.0),
            limit_lower=-cfg.base_range, limit_upper=cfg.base_range, target_ke=cfg.stiffness, target_kd=cfg.damping,
            effort_limit=cfg.base_effort, label="slide_x",
        )
        link_y = builder.add_link(mass=2.0, inertia=inertia, label="slider_y")
        jy = builder.add_joint_prismatic(
            link_x, link_y, parent_xform=wp.transform_identity(), child_xform=wp.transform_identity(),
            axis=(0.0, 1.0, 0.0), limit_lower=-cfg.base_range, limit_upper=cfg.base_range,
            target_ke=cfg.stiffness, target_kd=cfg.damping, effort_limit=cfg.base_effort, label="slide_y",
        )
        builder.add_articulation([jx, jy], label="franka")
        parent = link_y
    try:
        builder.add_urdf(
            text,
            xform=wp.transform_identity(),
            parent_body=parent,
            floating=False,
            enable_self_collisions=False,
            collapse_fixed_joints=True,
            package_dirs=package_dirs,
        )
    except Exception as exc:  # malformed URDF or missing mesh: say which file
        raise ValueError(f"Could not import the Franka URDF ({cfg.urdf_path or find_panda_urdf()}): {exc}") from exc

    labels = builder.body_label

    def find(name):
        for i in range(builder.body_count):
            if labels[i].endswith(name):
                return i
        raise ValueError(f"Franka URDF has no body {name!r}")

    num_dof = builder.joint_dof_count
    expected = 11 if cfg.slider_base else 9
    if num_dof != expected:
        raise ValueError(f"Franka import produced {num_dof} DoFs, expected {expected}")
    num_pd = num_dof - 2
    # Drives: PD on base + arm, effort on fingers.
    for d in range(num_dof):
        if d < num_pd:
            builder.joint_target_ke[d] = cfg.stiffness
            builder.joint_target_kd[d] = cfg.damping
            builder.joint_armature[d] = cfg.armature
        else:
            builder.joint_target_ke[d] = 0.0
            builder.joint_target_kd[d] = 0.0
            builder.joint_effort_limit[d] = cfg.finger_effort
            builder.joint_armature[d] = cfg.finger_armature
            builder.joint_damping[d] = cfg.finger_damping
    q_start = np.zeros(num_dof, dtype=np.float32)
    off = 2 if cfg.slider_base else 0
    q_start[off : off + 7] = np.asarray(cfg.arm_q, dtype=np.float32)
    q_start[off + 7 :] = cfg.finger_q
    lower = np.asarray(builder.joint_limit_lower[:num_dof], dtype=np.float32)
    upper = np.asarray(builder.joint_limit_upper[:num_dof], dtype=np.float32)
    q_start = np.clip(q_start, lower, upper)
    for d in range(num_dof):
        builder.joint_q[d] = float(q_start[d])
        builder.joint_target_q[d] = float(q_start[d])

    if cfg.gravity_compensation:
        attr = builder.custom_attributes["mujoco:gravcomp"]
        if attr.values is None:
            attr.values = {}
        for b in range(builder.body_count):
            attr.values[b] = 1.0

    layout = RobotLayout(
        num_dof=num_dof,
        num_pd=num_pd,
        dof_start=0,
        body_start=0,
        body_count=builder.body_count,
        hand_body=find("panda_link7"),
        finger_bodies=(find("panda_leftfinger"), find("panda_rightfinger")),
        link_bodies=list(range(builder.body_count)),
        dof_lower=lower,
        dof_upper=upper,
        q_start=q_start,
        mount_pos_world=np.zeros(3),
    )
    return builder, layout
