"""The small outputs of a captured env step gathered into one flat buffer per dtype.

A CUDA graph overwrites its outputs at its next replay, so every replay's outputs are copied
before they are handed out (rsl-rl keeps step t's observations and log values past step t + 1).
Cloned one by one that is about ten tiny launches per step. Here the graph itself writes its
small outputs into one flat buffer per dtype (one ``torch.cat`` per dtype, inside the graph),
and after the replay one clone per dtype copies them all; the copies handed out are views of
those clones. Tensors that alias (the same tensor under two names) stay one tensor.
"""

from __future__ import annotations

import torch


class PackedOutputs:
    """Flat per-dtype buffers for a fixed list of source tensors (a captured step's outputs)."""

    def __init__(self, sources: list[torch.Tensor]):
        uniq: dict[int, torch.Tensor] = {}
        for t in sources:
            if not torch.is_tensor(t):
                raise TypeError(f"PackedOutputs takes tensors, got {type(t).__name__}")
            uniq.setdefault(id(t), t)
        self.sources: list[torch.Tensor] = list(uniq.values())
        """The distinct source tensors, in first-seen order (any dtype and shape, one device)."""
        devices = {t.device for t in self.sources}
        if len(devices) > 1:
            raise ValueError(f"PackedOutputs: sources on several devices {sorted(map(str, devices))}")
        self._groups: list[tuple[torch.Tensor, list[torch.Tensor]]] = []
        """(flat buffer [sum of numels] of one dtype, its sources in order)."""
        self._where: dict[int, tuple[int, int, int, torch.Size]] = {}
        """id(source) -> (group index, offset, numel, shape)."""
        by_dtype: dict[torch.dtype, list[torch.Tensor]] = {}
        for t in self.sources:
            by_dtype.setdefault(t.dtype, []).append(t)
        for dtype, ts in by_dtype.items():
            gi, off = len(self._groups), 0
            for t in ts:
                self._where[id(t)] = (gi, off, t.numel(), t.shape)
                off += t.numel()
            self._groups.append((torch.empty(off, dtype=dtype, device=ts[0].device), ts))

    @property
    def num_buffers(self) -> int:
        """Flat buffers (= dtypes) = clone launches per :meth:`copies`."""
        return len(self._groups)

    def write(self):
        """Gather the sources into the flat buffers (call inside the capture, after the step)."""
        for flat, ts in self._groups:
            if flat.numel():
                torch.cat([t.reshape(-1) for t in ts], out=flat)

    def copies(self) -> dict[int, torch.Tensor]:
        """id(source) -> a fresh copy of what the last :meth:`write` gathered (views of one clone
        per dtype: later writes do not change them)."""
        clones = [flat.clone() for flat, _ in self._groups]
        return {k: clones[gi][off : off + n].view(shape) for k, (gi, off, n, shape) in self._where.items()}
