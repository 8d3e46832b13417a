"""Small helpers shared by the kernel launchers (torch <-> warp interop, validation, launches).

Every launcher in this package takes torch tensors (or warp arrays, converted to torch views) on
one device, allocates its outputs with torch on that device and launches its kernel there on the
stream torch is currently using, so no copy and no host synchronisation happens. Validation only
reads shapes, dtypes and devices, never values.
"""

from __future__ import annotations

import torch
import warp as wp

wp.init()  # idempotent; from_torch/device_from_torch need the runtime

__all__ = [
    "as_torch",
    "check_shape",
    "float3",
    "launch",
    "pose7",
    "tile_block_dim",
    "to_wp",
    "wp_device",
]

# Threads per block for the kernels that use block-wide tile reductions on CUDA. On the CPU Warp
# runs one thread per block (block_dim 1) unless `wp.config.enable_cpu_blocks` is set, so the CPU
# launchers always pass 1 and the kernels loop over their block's work with stride `block_dim()`.
CUDA_BLOCK = 256


def as_torch(x, name: str = "tensor") -> torch.Tensor:
    """A torch view of ``x`` (a torch tensor is returned as is; a warp array is wrapped zero-copy)."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, wp.array):
        return wp.to_torch(x)
    raise TypeError(f"{name}: expected a torch.Tensor or warp.array, got {type(x).__name__}")


def check_shape(t: torch.Tensor, name: str, shape: tuple) -> None:
    """Check ``t.shape`` against ``shape``; ``None`` entries match any size."""
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(t.shape)}")


def float3(x, name: str, lead: tuple) -> torch.Tensor:
    """``x`` as a contiguous float32 tensor of shape ``lead + (3,)``."""
    t = as_torch(x, name)
    check_shape(t, name, tuple(lead) + (3,))
    return t.to(torch.float32).contiguous()


def pose7(x, name: str, lead: tuple) -> torch.Tensor:
    """Poses ``(px, py, pz, qx, qy, qz, qw)`` as a contiguous float32 tensor ``lead + (7,)``.

    A warp array of ``wp.transform`` is accepted too (its memory layout is the same 7 floats).
    """
    if isinstance(x, wp.array) and x.dtype == wp.transform:
        x = wp.to_torch(x)  # [..., 7]
    t = as_torch(x, name)
    check_shape(t, name, tuple(lead) + (7,))
    return t.to(torch.float32).contiguous()


def int32(x, name: str, shape: tuple) -> torch.Tensor:
    t = as_torch(x, name)
    check_shape(t, name, shape)
    if t.dtype == torch.bool or t.dtype.is_floating_point:
        raise TypeError(f"{name}: expected an integer tensor, got {t.dtype}")
    return t.to(torch.int32).contiguous()


def boolean(x, name: str, shape: tuple) -> torch.Tensor:
    t = as_torch(x, name)
    check_shape(t, name, shape)
    return t.to(torch.bool).contiguous()


def same_device(*tensors: torch.Tensor) -> torch.device:
    dev = tensors[0].device
    for t in tensors[1:]:
        if t is not None and t.device != dev:
            raise ValueError(f"all tensors must be on one device, got {dev} and {t.device}")
    return dev


def wp_device(device: torch.device):
    return wp.device_from_torch(device)


def to_wp(t: torch.Tensor, dtype=None):
    """Zero-copy warp kernel argument for a contiguous torch tensor (``dtype`` e.g. ``wp.vec3`` folds the
    last dim). Returns a low-level array descriptor (``return_ctype``: about half the host cost of a
    ``wp.array``), valid only as a ``wp.launch`` input; use :func:`to_wp_array` for other warp APIs."""
    if t.dtype == torch.bool:
        dtype = wp.bool
    return wp.from_torch(t, dtype=dtype, return_ctype=True)


def to_wp_array(t: torch.Tensor, dtype=None):
    """Zero-copy ``wp.array`` view of a contiguous torch tensor."""
    if t.dtype == torch.bool:
        dtype = wp.bool
    return wp.from_torch(t, dtype=dtype)


def tile_block_dim(device: torch.device) -> int:
    """Threads per block for the tile-reduction kernels on ``device`` (1 on the CPU)."""
    return 1 if device.type == "cpu" else CUDA_BLOCK


_STREAMS: dict = {}


def wp_stream(device: torch.device):
    """The warp stream wrapping torch's current CUDA stream on ``device`` (cached per stream)."""
    ts = torch.cuda.current_stream(device)
    key = (ts.device.index, ts.cuda_stream)
    s = _STREAMS.get(key)
    if s is None:
        s = _STREAMS[key] = wp.stream_from_torch(ts)
    return s


# While a CPU launch runs, the block size the same launch has on a CUDA device (top of this stack;
# launchers whose block size depends on the device say it with ``cuda_block_dim``).
# train/prebuild_cuda_cache.py reads it to build, without a GPU, the CUDA module variant
# (Warp hashes each module per block size) that a GPU machine will look up in its kernel cache.
CPU_LAUNCH_CUDA_BLOCK: list[int] = []


def launch_tiled(kernel, dim, inputs, device: torch.device, block_dim: int, cuda_block_dim: int | None = None) -> None:
    """``wp.launch_tiled`` on ``device`` (torch's current stream on CUDA). Warp runs tiles with one
    thread per block on the CPU (unless ``wp.config.enable_cpu_blocks``), so the kernel must size
    its work by ``wp.block_dim()`` and the caller pass the block it sized the grid for;
    ``cuda_block_dim``: the block this launch has on a CUDA device, where it differs."""
    if device.type == "cuda":
        s = wp_stream(device)
        wp.launch_tiled(kernel, dim=dim, inputs=inputs, device=s.device, stream=s, block_dim=block_dim)
    else:
        CPU_LAUNCH_CUDA_BLOCK.append(int(cuda_block_dim or block_dim))
        try:
            wp.launch_tiled(kernel, dim=dim, inputs=inputs, device="cpu", block_dim=block_dim)
        finally:
            CPU_LAUNCH_CUDA_BLOCK.pop()


def launch(kernel, dim, inputs, device: torch.device, block_dim: int | None = None,
           cuda_block_dim: int | None = None) -> None:
    """Launch ``kernel`` on ``device`` (on torch's current stream when it is a CUDA device).
    ``block_dim``: threads per block on this device (default 256 on CUDA, 1 on the CPU);
    ``cuda_block_dim``: the block this launch has on a CUDA device, where the caller chose
    ``block_dim`` by device."""
    if device.type == "cuda":
        s = wp_stream(device)
        wp.launch(kernel, dim=dim, inputs=inputs, device=s.device, stream=s, block_dim=block_dim or 256)
    else:
        CPU_LAUNCH_CUDA_BLOCK.append(int(cuda_block_dim or block_dim or 256))
        try:
            wp.launch(kernel, dim=dim, inputs=inputs, device="cpu", block_dim=block_dim or 1)
        finally:
            CPU_LAUNCH_CUDA_BLOCK.pop()
