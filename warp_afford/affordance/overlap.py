"""Run one piece of GPU work beside another: a function in a second Python thread on its own CUDA stream.

The runner uses it to train the Contact Predictor while the PPO update runs (``AffordanceCfg.overlap_update``).
The two share no tensors: the CP update reads the contact buffers, canonical clouds and success rates and
writes the CP, its optimiser and the per-object scores; the PPO update reads the rollout storage and writes
the policy and its optimiser. So running them at once gives the results of running them one after the
other, only in less time when the card has room for both (``train/bench_overlap.py`` measures it).

Ordering across the streams, the only synchronisation needed:
- start: the side stream waits for everything queued so far on the caller's stream (the rollout's
  inserts into the contact buffers, the DGT of this iteration);
- ``result()``: the caller joins the thread, then its stream waits for the side stream, so the next
  rollout sees the new scores.
Tensors the function allocates live on the side stream and are used there only; its inputs are allocated
before the start and kept alive by the caller until ``result()`` returns.

On the CPU (tests) there are no streams: the function runs in the thread alone; PyTorch releases the
GIL inside its ops, so the two still overlap, and the results are again those of a sequential run.
"""

from __future__ import annotations

import threading
from typing import Any, Callable

import torch


class SideStreamJob:
    """``fn()`` started in a thread (on ``stream`` when ``device`` is CUDA); ``result()`` joins and returns it.

    Args:
        fn: the work; it must not touch tensors the caller's thread uses before ``result()``.
        device: where ``fn``'s tensors live.
        stream: the side stream (``torch.cuda.Stream``, reused across calls by the caller); ignored on the CPU.
    """

    def __init__(self, fn: Callable[[], Any], device: torch.device, stream: "torch.cuda.Stream | None" = None):
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"
        self.stream = stream
        if self.cuda:
            if stream is None:
                raise ValueError("SideStreamJob on a CUDA device needs a side stream")
            stream.wait_stream(torch.cuda.current_stream(self.device))  # the rollout's writes come first
        self._out: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn,), name="warp-afford-cp-update", daemon=True)
        self._thread.start()

    def _run(self, fn):
        try:
            if self.cuda:
                # A new thread starts on device 0 with the default stream: set both for this device.
                with torch.cuda.device(self.device), torch.cuda.stream(self.stream):
                    self._out = fn()
            else:
                self._out = fn()
        except BaseException as e:  # re-raised in the caller's thread by result()
            self._error = e

    def result(self) -> Any:
        """Wait for ``fn`` (thread and stream); re-raise its exception in this thread, or return its value."""
        self._thread.join()
        if self.cuda:
            torch.cuda.current_stream(self.device).wait_stream(self.stream)
        if self._error is not None:
            raise self._error
        return self._out
