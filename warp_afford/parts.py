"""Numbered parts: one byte string split into files small enough for the device's transfer limits
(a call carries at most 64 MiB and returns at most 8 files of 16 MiB), and joined back.

Used by ``train/pack_runs.py`` (training runs) and ``train/prebuild_cuda_cache.py`` (Warp's cubins).
"""

from __future__ import annotations

import glob
import os


def write_parts(blob: bytes, out_dir: str, prefix: str, part_mib: float) -> list[str]:
    """Write ``blob`` as ``OUT_DIR/<prefix>00``, ``01``, ... of at most ``part_mib`` MiB each (at least
    one part); earlier ``<prefix>NN`` files there are removed first, since they would join into a
    corrupt whole. Returns the paths in order."""
    if part_mib <= 0:
        raise ValueError(f"part size must be positive, got {part_mib} MiB")
    step = max(1, int(part_mib * 2**20))
    os.makedirs(out_dir, exist_ok=True)
    for old in glob.glob(os.path.join(out_dir, glob.escape(prefix) + "*")):
        os.remove(old)
    parts = []
    for at in range(0, max(len(blob), 1), step):
        path = os.path.join(out_dir, f"{prefix}{len(parts):02d}")
        with open(path, "wb") as f:
            f.write(blob[at : at + step])
        parts.append(path)
    return parts


def join_parts(paths: list[str]) -> bytes:
    """The bytes of ``paths``, concatenated in the given order."""
    out = bytearray()
    for p in paths:
        with open(p, "rb") as f:
            out += f.read()
    return bytes(out)
