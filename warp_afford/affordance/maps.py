"""Affordance maps as pictures: PNG renders of object clouds coloured by score, and USD points.

``render_png`` is a tiny orthographic point splatter (numpy + zlib, no plotting dependency): points
are seen from the robot's side (the object's front faces -x), nearest point wins per pixel.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np


def _colormap(values: np.ndarray) -> np.ndarray:
    from ..usd_export import affordance_colors

    return affordance_colors(values)


def write_png(path: str, rgb: np.ndarray) -> str:
    """Write uint8 [H, W, 3] as an 8-bit RGB PNG."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].astype(np.uint8).tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)
    return path


def render_png(points_obj: np.ndarray, scores: np.ndarray, path: str, size: int = 256, radius: int = 2,
               yaw_deg: float = 35.0, pitch_deg: float = 25.0) -> str:
    """Render points [P, 3] (object frame, front facing -x) coloured by scores [P] in [0, 1] to a PNG."""
    p = np.asarray(points_obj, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) != len(s):
        raise ValueError(f"points must be [P, 3] and scores [P], got {p.shape} and {s.shape}")
    if len(p) == 0:
        raise ValueError("no points to render")
    p = p - p.mean(0)
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    # Camera in front of the object (towards -x), turned by yaw about z and raised by pitch.
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])  # view direction
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    u, v, depth = p @ right, p @ up, p @ fwd
    scale = 0.9 * size / max(np.ptp(u), np.ptp(v), 1e-6)
    px = np.clip((u - u.mean()) * scale + size / 2, 0, size - 1).astype(int)
    py = np.clip(size / 2 - (v - v.mean()) * scale, 0, size - 1).astype(int)
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    zbuf = np.full((size, size), np.inf)
    col = (_colormap(s) * 255).astype(np.uint8)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dx * dx + dy * dy > radius * radius:
                continue
            x, y = np.clip(px + dx, 0, size - 1), np.clip(py + dy, 0, size - 1)
            order = np.argsort(-depth)  # far first, near overwrite
            for i in order:
                if depth[i] < zbuf[y[i], x[i]]:
                    zbuf[y[i], x[i]] = depth[i]
                    img[y[i], x[i]] = col[i]
    return write_png(path, img)
