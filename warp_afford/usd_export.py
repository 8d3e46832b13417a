"""Export the env's scene and rollouts to USD (time-sampled), through Newton's ``ViewerUSD``.

All worlds of a scene share one coordinate frame and overlap (see ``scene.py``), so the export
places the exported worlds on a grid: ``ViewerUSD.set_visible_worlds(worlds)`` keeps only the
chosen worlds' shapes, and ``set_world_offsets((spacing, spacing, 0))`` gives them compact grid
offsets (in the sorted order of ``worlds``; shapes of no world, e.g. the ground, stay put). Both are
stock ``newton.viewer.ViewerBase`` features; what this module adds:

- checks: world indices and the output path are validated with errors that name the value
  (``set_visible_worlds`` itself silently drops bad indices; ``Usd.Stage.CreateNew`` fails late);
- pruning: ``ViewerBase.set_model`` builds the geometry prototypes of *all* worlds before
  ``set_visible_worlds`` can restrict them, so at ``close()`` prototypes under ``/root/geometry``
  that no shape instance references (and materials nothing binds) are removed from the file;
- annotations: every shape instance prim gets ``customData['warp_afford']`` = {``world``,
  ``shape`` (model shape index), ``body`` (the body label, e.g. ``door_left_10000/part``),
  ``role`` ('other' | 'hand' | 'part' | 'base')}, found with ``find_shape_prims``; the
  root layer's ``customLayerData['warp_afford']`` records task, worlds, offsets, objects and dt.
  The shape -> prim map is read from the viewer's shape batches (``ViewerBase._shape_instances``,
  a private attribute of Newton 1.8: prim ``<batch name>/instance_<i>`` draws shape
  ``batch.model_shapes[i]``);
- point clouds: ``add_points`` writes a ``UsdGeom.Points`` prim (per-point ``displayColor``),
  ``RolloutRecorder(points=True)`` logs the env's clouds (robot frame -> world frame -> grid
  offset), coloured by the affordance channel (index 4) with ``affordance_colors``.

Layout written by ``ViewerUSD`` (Z up, metres): ``/root`` (default prim), ``/root/geometry/*``
(invisible prototypes), ``/root/model/shapes/shape_<k>/instance_<i>`` (one prim per shape,
translate/orient/scale time samples), ``/root/Materials``; clouds go to ``/root/clouds/world_<w>``.
Time code = frame = floor(t * fps), t = step * ``env.cfg.dt``; fps defaults to round(1 / dt).
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import numpy as np

from .clouds import CH_AFFORDANCE, CH_FINGER

NS = "warp_afford"
ROLE_NAMES = ("other", "hand", "part", "base")
USD_SUFFIXES = (".usda", ".usd", ".usdc")
FINGER_COLOR = (0.2, 0.85, 0.3)


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------


def _check_worlds(env, worlds) -> list[int]:
    """Sorted unique world indices (all worlds for None); ValueError naming a bad entry."""
    E = int(env.num_envs)
    if worlds is None:
        return list(range(E))
    if isinstance(worlds, (int, np.integer)) and not isinstance(worlds, bool):
        worlds = [worlds]
    out = []
    for w in worlds:
        if isinstance(w, bool) or not isinstance(w, (int, np.integer)):
            raise ValueError(f"worlds entry {w!r} is not an integer world index (this env has worlds 0..{E - 1})")
        if not 0 <= int(w) < E:
            raise ValueError(f"world index {int(w)} is out of range: this env has {E} worlds (0..{E - 1})")
        out.append(int(w))
    if not out:
        raise ValueError("worlds is empty: pass None (all worlds) or at least one world index")
    return sorted(set(out))


def _check_output_path(path) -> Path:
    """Absolute output path with an existing (created if needed) directory; clear errors otherwise."""
    p = Path(os.fspath(path)).expanduser()
    if p.suffix not in USD_SUFFIXES:
        raise ValueError(f"USD output path {str(path)!r} must end in .usda, .usd or .usdc")
    p = p.resolve()
    if p.is_dir():
        raise ValueError(f"USD output path {str(p)!r} is a directory; give a file name ending in .usda/.usd/.usdc")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"Cannot create the directory {str(p.parent)!r} for the USD output {str(p)!r}: {e}") from e
    if not os.access(p.parent, os.W_OK):
        raise PermissionError(f"Directory {str(p.parent)!r} of the USD output {str(p)!r} is not writable")
    return p


def _spacing3(env, spacing) -> tuple[float, float, float]:
    """Grid spacing vector: a scalar s gives s along the two horizontal axes, 0 along up."""
    if np.isscalar(spacing):
        s = float(spacing)
        if not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"spacing={spacing!r} must be a finite number >= 0 [m]")
        v = [s, s, s]
        v[int(env.model.up_axis)] = 0.0
        return tuple(v)
    v = tuple(float(x) for x in spacing)
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"spacing={spacing!r} must be a number or 3 finite numbers [m]")
    return v


# --------------------------------------------------------------------------------------------
# Point clouds
# --------------------------------------------------------------------------------------------


def affordance_colors(values) -> np.ndarray:
    """float32 [P, 3]: a blue (0) -> cyan -> green -> yellow -> red (1) colormap of ``values`` [P]."""
    v = np.clip(np.nan_to_num(np.asarray(values, dtype=np.float32).reshape(-1), nan=0.0), 0.0, 1.0)
    r = np.clip(1.5 - np.abs(4.0 * v - 3.0), 0.0, 1.0)
    g = np.clip(1.5 - np.abs(4.0 * v - 2.0), 0.0, 1.0)
    b = np.clip(1.5 - np.abs(4.0 * v - 1.0), 0.0, 1.0)
    return np.stack([r, g, b], axis=1).astype(np.float32)


def _define_ancestors(stage, prim_path):
    from pxr import Sdf

    for p in Sdf.Path(prim_path).GetParentPath().GetPrefixes():
        if p != Sdf.Path.absoluteRootPath and not stage.GetPrimAtPath(p):
            stage.DefinePrim(p, "Scope")


def add_points(stage_or_path, points_world, colors=None, prim_path: str = "/root/points", time=None,
               width: float = 0.01):
    """Write points as a ``UsdGeom.Points`` prim (per-point ``displayColor``); returns the prim path.

    Args:
        stage_or_path: an open ``Usd.Stage`` (not saved here), or a USD file path (opened, or
            created if missing, and saved).
        points_world: float [P, 3] positions in the stage's frame (for a scene export: the world
            frame plus that world's grid offset, see ``RolloutRecorder.world_offset``).
        colors: float [P, 3] RGB in [0, 1], or None (plain grey); ``affordance_colors`` maps
            affordance values.
        prim_path: the Points prim; missing ancestors become ``Scope`` prims. Under ``/root`` it
            picks up the exported scene's root scaling.
        time: a time code (frame) for time-sampled points, or None for default (static) values.
        width: point diameter [m].
    """
    from pxr import Sdf, Usd, UsdGeom, Vt

    pts = np.asarray(points_world, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must have shape [P, 3], got {pts.shape}")
    if colors is None:
        cols = np.full_like(pts, 0.6)
    else:
        cols = np.asarray(colors, dtype=np.float32)
        if cols.shape != pts.shape:
            raise ValueError(f"colors must have shape {pts.shape} like points_world, got {cols.shape}")
    opened = not isinstance(stage_or_path, Usd.Stage)
    if opened:
        path = Path(os.fspath(stage_or_path)).expanduser().resolve()
        if path.exists():
            stage = Usd.Stage.Open(str(path))
        else:
            path = _check_output_path(path)
            layer = Sdf.Layer.Find(str(path))
            stage = Usd.Stage.Open(layer) if layer is not None else Usd.Stage.CreateNew(str(path))
        if stage is None:
            raise OSError(f"Cannot open the USD stage {str(path)!r}")
    else:
        stage = stage_or_path
    tc = Usd.TimeCode.Default() if time is None else Usd.TimeCode(float(time))
    _define_ancestors(stage, prim_path)
    prim = UsdGeom.Points.Define(stage, prim_path)
    prim.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts), tc)
    prim.GetWidthsAttr().Set(Vt.FloatArray([float(width)]), tc)
    UsdGeom.Primvar(prim.GetWidthsAttr()).SetInterpolation(UsdGeom.Tokens.constant)
    color_pv = prim.GetDisplayColorPrimvar()
    color_pv.SetInterpolation(UsdGeom.Tokens.vertex)
    color_pv.Set(Vt.Vec3fArray.FromNumpy(cols), tc)
    if len(pts):
        prim.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)])), tc)
    if opened:
        stage.GetRootLayer().Save()
    return prim.GetPath().pathString


# --------------------------------------------------------------------------------------------
# Recorder
# --------------------------------------------------------------------------------------------


class RolloutRecorder:
    """Writes the env's worlds to a time-sampled USD file with ``newton.viewer.ViewerUSD``.

    The constructor logs the current ``env.state`` as frame 0; call ``record()`` after each
    ``env.step`` (the k-th call logs t = k * ``env.cfg.dt``) and ``close()`` at the end (also a
    context manager). Envs that reset during the rollout jump back to their start pose.

    Args:
        env: an ``AffordEnv``.
        path: output ``.usda`` (text) / ``.usd`` / ``.usdc``; its directory is created if needed.
        worlds: world indices to export (None: all), placed on a compact grid in sorted order.
        spacing: grid spacing [m] (a number: along both horizontal axes) or a 3-vector.
        fps: time codes per second; None gives round(1 / env.cfg.dt) (one frame per step).
        points: also log each exported world's point cloud under ``/root/clouds/world_<w>``,
            coloured by affordance (finger points green).
        point_width: cloud point diameter [m].
    """

    def __init__(self, env, path, worlds=None, spacing=2.5, fps=None, points: bool = False,
                 point_width: float = 0.008):
        import newton

        self.env = env
        self.worlds = _check_worlds(env, worlds)
        self.path = _check_output_path(path)
        dt = float(env.cfg.dt)
        self.fps = int(round(1.0 / dt)) if fps is None else int(fps)
        if self.fps <= 0:
            raise ValueError(f"fps={fps!r} must be a positive integer")
        self.spacing = _spacing3(env, spacing)
        self.points = bool(points)
        self.point_width = float(point_width)
        self.step = 0
        self._closed = False
        self._annotated = False

        v = newton.viewer.ViewerUSD(str(self.path), fps=self.fps, up_axis="Z", num_frames=None)
        v.set_model(env.model)
        if self.worlds != list(range(env.num_envs)):
            v.set_visible_worlds(self.worlds)
        v.set_world_offsets(self.spacing)
        self.viewer = v
        self.stage = v.stage
        offsets = v.world_offsets.numpy() if v.world_offsets is not None else np.zeros((env.num_envs, 3))
        self.world_offsets = np.asarray(offsets, dtype=np.float64)
        """float64 [E, 3]: grid offset of each world in the file (zeros for worlds not exported)."""
        self._write_layer_data()
        self.record(_advance=False)

    # ------------------------------------------------------------------------------------------
    def world_offset(self, world: int) -> np.ndarray:
        """float64 [3]: the grid offset added to world ``world``'s positions in the file."""
        return self.world_offsets[_check_worlds(self.env, [world])[0]]

    @property
    def time(self) -> float:
        """Simulation time [s] of the last logged frame."""
        return self.step * float(self.env.cfg.dt)

    @property
    def frame(self) -> int:
        """Time code of the last logged frame."""
        return int(math.floor(self.time * self.fps + 1.0e-4))  # as ViewerUSD.begin_frame

    def record(self, obs=None, *, _advance: bool = True):
        """Log ``env.state`` at t = step * dt (call after each ``env.step``).

        ``obs``: the step's observations, reused for the clouds when ``points=True`` (otherwise
        ``env.get_observations()`` is called).
        """
        if self._closed:
            raise RuntimeError(f"RolloutRecorder for {str(self.path)!r} is closed")
        if _advance:
            self.step += 1
        v = self.viewer
        v.begin_frame(self.time)
        v.log_state(self.env.state)
        if self.points:
            self._log_clouds(obs)
        v.end_frame()
        if not self._annotated:
            self._annotate_shapes()
            self._annotated = True

    def close(self) -> Path:
        """Prune unused prototypes, save the file; returns its path. Idempotent."""
        if not self._closed:
            self._prune_unused()
            self.viewer.close()
            self._closed = True
            self.stage = None
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------------------------------
    def _log_clouds(self, obs):
        env = self.env
        if obs is None:
            obs = env.get_observations()
        pts = obs["points"].detach().to("cpu").numpy()
        mount = env.mount_world.detach().to("cpu").numpy()
        for w in self.worlds:
            p = pts[w]
            xyz = p[:, :3] + mount[w] + self.world_offsets[w]
            colors = affordance_colors(p[:, CH_AFFORDANCE])
            colors[p[:, CH_FINGER] > 0.5] = FINGER_COLOR
            add_points(self.stage, xyz, colors, f"{self.viewer._root_path}/clouds/world_{w}", time=self.frame,
                       width=self.point_width)

    def _write_layer_data(self):
        from pxr import Gf, Vt

        env = self.env
        names = [o.name for o in env.scene.objects]
        data = {  # typed Vt arrays: plain Python lists cannot be written to .usdc
            "task": str(getattr(env.task, "name", type(env.task).__name__)),
            "num_envs": int(env.num_envs),
            "worlds": Vt.IntArray([int(w) for w in self.worlds]),
            "world_offsets": Vt.Vec3dArray([Gf.Vec3d(*map(float, self.world_offsets[w])) for w in self.worlds]),
            "world_objects": Vt.StringArray([names[int(env.scene.world_object[w])] for w in self.worlds]),
            "dt": float(env.cfg.dt),
            "fps": int(self.fps),
        }
        layer = self.stage.GetRootLayer()
        cld = dict(layer.customLayerData)
        cld[NS] = data
        layer.customLayerData = cld

    def _shape_prims(self):
        """Yields (prim path, shape index) of every shape instance the viewer wrote."""
        v = self.viewer
        batches = getattr(v, "_shape_instances", None)
        if batches is None:
            warnings.warn("newton ViewerUSD has no _shape_instances: shape prims are not annotated", stacklevel=3)
            return
        for batch in batches.values():
            base = v._get_path(batch.name)
            for i, s in enumerate(np.asarray(batch.model_shapes).tolist()):
                yield f"{base}/instance_{i}", int(s)

    def _annotate_shapes(self):
        model, sc = self.env.model, self.env.scene
        shape_world = model.shape_world.numpy()
        shape_body = model.shape_body.numpy()
        labels = list(getattr(model, "body_label", []) or [])
        for path, s in self._shape_prims():
            prim = self.stage.GetPrimAtPath(path)
            if not prim:
                continue
            b = int(shape_body[s])
            prim.SetCustomDataByKey(NS, {
                "world": int(shape_world[s]),
                "shape": s,
                "body": labels[b] if 0 <= b < len(labels) else ("" if b < 0 else str(b)),
                "role": ROLE_NAMES[int(sc.shape_role[s])],
            })

    def _prune_unused(self):
        """Remove prototypes no instance references and materials nothing binds (subset exports)."""
        from pxr import UsdShade

        stage, root = self.stage, self.viewer._root_path
        geom = stage.GetPrimAtPath(f"{root}/geometry")
        if not geom:
            return
        used = set()
        for prim in stage.Traverse():
            if not prim.GetPath().HasPrefix(geom.GetPath()):
                for spec in prim.GetPrimStack():
                    used.update(r.primPath for r in spec.referenceList.GetAddedOrExplicitItems() if r.primPath)
        for c in geom.GetChildren():
            if c.GetPath() not in used:
                stage.RemovePrim(c.GetPath())
        mats = stage.GetPrimAtPath(f"{root}/Materials")
        if not mats:
            return
        bound = set()
        for prim in stage.Traverse():
            rel = UsdShade.MaterialBindingAPI(prim).GetDirectBindingRel()
            if rel:
                bound.update(rel.GetTargets())
        for m in mats.GetChildren():
            if m.GetPath() not in bound:
                stage.RemovePrim(m.GetPath())


# --------------------------------------------------------------------------------------------
# One-call helpers
# --------------------------------------------------------------------------------------------


def export_scene(env, path, worlds=None, spacing=2.5, points: bool = False) -> Path:
    """Write the current state of ``worlds`` (None: all) of ``env`` to ``path`` (one frame); returns the path."""
    rec = RolloutRecorder(env, path, worlds=worlds, spacing=spacing, points=points)
    return rec.close()


def _make_policy(env, policy, seed: int = 0):
    import torch

    if callable(policy):
        return policy
    if policy == "zero":
        return lambda obs: torch.zeros(env.num_envs, env.num_actions, device=env.device)
    if policy == "random":
        gen = torch.Generator(device=env.device)
        gen.manual_seed(int(seed))
        return lambda obs: torch.rand(env.num_envs, env.num_actions, generator=gen, device=env.device) * 2.0 - 1.0
    if policy == "scripted":
        from .scripted import ScriptedPolicy

        sp = ScriptedPolicy(env)
        return lambda obs: sp()
    raise ValueError(f"policy={policy!r}: pass a callable obs -> actions, 'zero', 'random' or 'scripted'")


def record_rollout(env, path, policy, steps: int, worlds=None, spacing=2.5, fps=None, points: bool = False) -> Path:
    """Step ``env`` ``steps`` times with ``policy`` from its current state and record to ``path``.

    ``policy``: a callable obs -> actions [E, A], or 'zero', 'random' (uniform in [-1, 1], seeded
    by ``env.seed``), 'scripted' (``warp_afford.scripted.ScriptedPolicy``). The env is not reset
    first. Returns the written path (frames 0..steps).
    """
    steps = int(steps)
    if steps < 0:
        raise ValueError(f"steps={steps} must be >= 0")
    act = _make_policy(env, policy, seed=getattr(env, "seed", 0))
    with RolloutRecorder(env, path, worlds=worlds, spacing=spacing, fps=fps, points=points) as rec:
        obs = env.get_observations()
        for _ in range(steps):
            obs, _, _, _ = env.step(act(obs))
            rec.record(obs)
    return rec.path


def find_shape_prims(stage_or_path, world=None, body=None, role=None) -> list[str]:
    """Paths of exported shape prims matching ``world`` (index), ``body`` (label, or its last
    component such as 'part' or 'panda_link7') and ``role`` ('other' | 'hand' | 'part' | 'base')."""
    from pxr import Usd

    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else Usd.Stage.Open(os.fspath(stage_or_path))
    out = []
    for prim in stage.Traverse():
        cd = prim.GetCustomDataByKey(NS)
        if not cd or "shape" not in cd:
            continue
        if world is not None and cd.get("world") != int(world):
            continue
        lab = cd.get("body", "")
        if body is not None and not (lab == body or lab.endswith("/" + body)):
            continue
        if role is not None and cd.get("role") != role:
            continue
        out.append(prim.GetPath().pathString)
    return out


__all__ = [
    "RolloutRecorder",
    "add_points",
    "affordance_colors",
    "export_scene",
    "find_shape_prims",
    "record_rollout",
]
