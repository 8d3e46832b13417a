"""Stage timing on the device's own clock: CUDA events on a GPU (no host sync until read), the
host clock on the CPU. Used by the env's per-step profile and the runner's per-iteration profile."""

from __future__ import annotations

import time

import torch


class StageTimer:
    """``mark(name)`` closes the stage that began at the previous mark and names it ``name``."""

    def __init__(self, device):
        self.cuda = str(device).startswith("cuda")
        self.marks: list = []
        """(name, CUDA event or perf_counter seconds) per mark, in order."""

    def mark(self, name: str) -> None:
        if self.cuda:
            ev = torch.cuda.Event(enable_timing=True)
            ev.record()
        else:
            ev = time.perf_counter()
        self.marks.append((name, ev))

    def totals(self) -> dict:
        """Milliseconds per stage name, summed over every stage of that name (one sync on a GPU)."""
        if not self.marks:
            return {}
        if self.cuda:
            self.marks[-1][1].synchronize()
        out: dict = {}
        for (_, a), (name, b) in zip(self.marks, self.marks[1:]):
            dt = a.elapsed_time(b) if self.cuda else (b - a) * 1e3
            out[name] = out.get(name, 0.0) + dt
        return out

    def count(self, name: str) -> int:
        """How many marks carry ``name``."""
        return sum(1 for n, _ in self.marks if n == name)
