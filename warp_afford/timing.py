"""Stage timing on the device's own clock: CUDA events on a GPU (no host sync until read), the
host clock on the CPU. Used by the env's per-step profile and the runner's per-iteration profile."""

from __future__ import annotations

import contextlib
import os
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


STAGES = ("act", "env_step", "returns", "cp_update", "ppo_update")
"""The stages of one training iteration that :class:`IterationProfile` labels (``torch.profiler.record_function``)."""


def merged(intervals) -> list[tuple[float, float]]:
    """The union of ``intervals`` ((start, end) pairs; empty and reversed ones dropped) as sorted,
    disjoint (start, end) pairs."""
    out: list[list[float]] = []
    for a, b in sorted((float(a), float(b)) for a, b in intervals if b > a):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def covered(windows, intervals) -> float:
    """How much of the union of ``windows`` the union of ``intervals`` covers (same unit as theirs)."""
    total = 0.0
    ivs = merged(intervals)
    for lo, hi in merged(windows):
        total += sum(min(b, hi) - max(a, lo) for a, b in ivs if b > lo and a < hi)
    return total


def device_busy(events, stages) -> dict:
    """Per stage name: ``(span_us, busy_us)``: the union of the stage's device-side ranges (the
    profiler's GPU annotation of ``record_function``: first kernel start to last kernel end) and how much
    of it had at least one kernel or copy running (any thread's or stream's). ``events``: the profiler's
    ``FunctionEvent`` list. Empty where no device events were recorded (a CPU run)."""
    from torch.autograd import DeviceType

    dev = [e for e in events if e.device_type == DeviceType.CUDA]
    work = [(e.time_range.start, e.time_range.end) for e in dev
            if e.name not in stages and not getattr(e, "is_user_annotation", False)]
    out = {}
    for name in stages:
        spans = [(e.time_range.start, e.time_range.end) for e in dev if e.name == name]
        if spans:
            out[name] = (covered(spans, spans), covered(spans, work))
    return out


class IterationProfile:
    """``torch.profiler`` over one whole training iteration, its stages labelled (:data:`STAGES`).

    ``stage(name)`` is a context: the label while the profile runs, a no-op otherwise (the other
    iterations pay nothing). ``write(path)`` writes two tables: the kernels / operators by their own
    device time (CUDA) or host time (CPU), and by their total, where the stage labels add up what ran
    inside them; on CUDA then each stage's device span and how much of it the card was busy
    (:func:`device_busy`: the rest it waited for the host)."""

    def __init__(self, device, rows: int = 60):
        from torch.profiler import ProfilerActivity, profile

        self.cuda = str(device).startswith("cuda")
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if self.cuda else [])
        self.rows = int(rows)
        self.prof = profile(activities=acts)
        self.prof.start()

    @staticmethod
    def stage(profile: "IterationProfile | None", name: str):
        """``record_function(name)`` while ``profile`` runs, else a no-op context."""
        if profile is None:
            return contextlib.nullcontext()
        if name not in STAGES:
            raise ValueError(f"unknown stage {name!r}: one of {STAGES}")
        return torch.profiler.record_function(name)

    def write(self, path: str, header: str = "") -> None:
        """Stop the profile (synchronising the device first) and write its tables to ``path``."""
        if self.cuda:
            torch.cuda.synchronize()
        self.prof.stop()
        avg = self.prof.key_averages()
        dev = "cuda" if self.cuda else "cpu"
        parts = [header] if header else []
        for what, key in ((f"by self {dev} time", f"self_{dev}_time_total"), (f"by total {dev} time", f"{dev}_time_total")):
            parts.append(f"== {what}\n" + avg.table(sort_by=key, row_limit=self.rows, max_name_column_width=90))
        lines = ["== the card's busy time within each stage's device span (kernels and copies of any thread or "
                 "stream; the rest of the span it waited)"]
        try:
            busy = device_busy(self.prof.events(), STAGES) if self.cuda else {}
        except (AttributeError, TypeError) as exc:  # a torch whose events lack a field: the tables above still stand
            busy = {}
            lines.append(f"(not computed: {type(exc).__name__}: {exc})")
        for name, (span, work) in busy.items():
            lines.append(f"{name:12s} span {span / 1e3:9.1f} ms  busy {work / 1e3:9.1f} ms  "
                         f"({100 * work / max(span, 1e-9):5.1f} %)")
        if not busy and not self.cuda:
            lines.append("(no device kernels recorded: a CPU run)")
        elif not busy and len(lines) == 1:
            lines.append("(no device span of a stage recorded)")
        parts.append("\n".join(lines))
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.write("\n".join(parts) + "\n")
        os.replace(tmp, path)
