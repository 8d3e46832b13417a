"""Fused per-point MLP + max/mean pooling of the policy PointNet: Triton kernels, forward and backward.

The policy PointNet spends almost all its FLOPs in the per-point layers ``[C, D1, D2]`` (reference
``[9, 256, 256]``: about 136 kFLOP per point forward). Unfused (eager or ``torch.compile``), every
layer's ``[B*P, 256]`` activations go through HBM (8.9 GB per layer for an 8184-cloud minibatch in
bf16) and are saved for the backward pass; fused, they live in registers and only the pooled
``[B, D2]`` (plus the argmax of every max-pooled channel) is written::

    h1 = relu(x @ W1^T + b1)          [B, P, D1]   (never stored)
    z2 = h1 @ W2^T + b2,  h2 = relu(z2)  [B, P, D2] (never stored)
    pooled[b] = concat(max_p h2[b, p, :K], mean_p h2[b, p, K:])   [B, D2]

Backward (``dpooled`` [B, D2] given), recomputing ``h1`` from ``x``:

- a max-pooled channel ``c`` sends its whole gradient to its argmax point ``idx[b, c]`` (the first
  one, as ``torch.max(dim)`` does; zero when the maximum is 0, where the ReLU has no gradient). That
  gradient is sparse, so those channels need no loop over the points: only ``x[b, idx[b, c]]``.
- a mean-pooled channel sends ``dpooled[b, c] / P`` to every point with ``z2 > 0``: one loop over
  the points with three small GEMMs per tile (``z2``, ``dW2 += dz2^T h1``, ``dh1 = dz2 W2``) plus
  ``dW1 += dz1^T x`` (``dz1 = dh1 * (h1 > 0)`` is linear in ``dh1``, so every column block adds its
  own share of ``dW1`` and ``db1``).

Each backward program reduces a group of clouds into per-program partial weight gradients, which
``torch.sum`` adds up (deterministic: no atomics). The inputs ``x`` get no gradient (they are
observations); the weights are float32 and cast to the dot dtype (bf16 on CUDA) in the kernels,
with float32 accumulation, which is what bf16 autocast does to the unfused layers.

Triton's CPU interpreter (``TRITON_INTERPRET=1``) runs these kernels in the tests; it has no bf16
dot, so there they use float32 or float16 dots (``dot_dtype``).
"""

from __future__ import annotations

import os
from collections import OrderedDict

import torch

try:  # Triton ships with CUDA builds of torch; the CPU tests install it and run its interpreter
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - exercised where triton is absent
    triton = None
    tl = None

__all__ = ["fused_available", "fused_block_n", "fused_point_mlp_pool", "gemm_backward", "reference_point_mlp_pool"]

GEMM_CHUNK = 1024
"""Default clouds per chunk of the ``"gemm"`` / ``"gemm_graph"`` backward (the encoder, this module
and ``train/run.py --gemm-chunk`` all take it from here; ``train/bench_fused.py --gemm-chunks`` times
other sizes)."""


def triton_runs_on(device: torch.device | str, what: str) -> tuple[bool, str]:
    """Whether this module's (or another's) Triton kernels can run for tensors on ``device``: (ok, reason
    when not, starting with ``what``, e.g. ``"the fused PointNet runs"``)."""
    device = torch.device(device)
    if triton is None:
        return False, "triton is not installed (CUDA builds of torch ship it; `pip install triton`)"
    if device.type == "cuda" or os.environ.get("TRITON_INTERPRET") == "1":
        return True, ""
    return False, f"{what} on CUDA (or on the CPU under TRITON_INTERPRET=1), not on {device}"


def fused_available(device: torch.device | str) -> tuple[bool, str]:
    """Whether the fused kernels can run on ``device``: (ok, reason when not)."""
    return triton_runs_on(device, "the fused PointNet runs")


def fused_block_n(d1: int, d2: int, max_channels: int, widest: int = 64) -> int:
    """The widest channel block (``widest``: 128 or 64, then 32, 16) that the layout ``[C, d1, d2]``
    with ``max_channels`` max-pooled channels allows; ValueError naming the bad size when none does.
    64 is the training default; forward-only calls take 128 (H100, session 7: 5.0 vs 6.5 ms forward
    at 4092 x 2112 points, but 34.1 vs 32.2 ms forward + backward)."""
    for name, v in (("D1", d1), ("D2", d2)):
        if v & (v - 1) or v < 16:
            raise ValueError(f"{name}={v}: the fused kernels need powers of two >= 16")
    for bn in (b for b in (128, 64, 32, 16) if b <= widest):
        if max_channels % bn == 0 and (d2 - max_channels) % bn == 0:
            return bn
    raise ValueError(f"max_channels={max_channels} and D2 - max_channels={d2 - max_channels} must be multiples of 16")


def reference_point_mlp_pool(x, w1, b1, w2, b2, max_channels: int) -> torch.Tensor:
    """Plain-torch twin of :func:`fused_point_mlp_pool` (float32): ``[B, P, C] -> [B, D2]``."""
    h1 = torch.relu(x @ w1.t() + b1)
    h2 = torch.relu(h1 @ w2.t() + b2)
    k = max_channels
    return torch.cat([h2[..., :k].max(dim=-2).values, h2[..., k:].mean(dim=-2)], dim=-1)


if triton is not None:

    @triton.jit
    def _fwd_kernel(
        x_ptr, w1_ptr, b1_ptr, w2_ptr, b2_ptr, out_ptr, idx_ptr,
        P, C, K,
        stride_xb, stride_xp,
        D1: tl.constexpr, BN: tl.constexpr, BM: tl.constexpr, CP: tl.constexpr, DT: tl.constexpr,
    ):
        # thread-to-data: program (b, nb) owns cloud b and output channels [nb*BN, nb*BN + BN); it walks
        # the cloud's points in tiles of BM rows, keeping a running max / argmax / sum per channel.
        b = tl.program_id(0).to(tl.int64)  # 64-bit offsets: B * P * C passes 2**31 at ~100k clouds
        nb = tl.program_id(1)
        cols = nb * BN + tl.arange(0, BN)
        ch = tl.arange(0, CP)
        d1 = tl.arange(0, D1)
        # W1 is [D1, C] (nn.Linear): load its transpose [CP, D1], zero-padded past C
        w1t = tl.load(w1_ptr + d1[None, :] * C + ch[:, None], mask=ch[:, None] < C, other=0.0).to(DT)
        b1 = tl.load(b1_ptr + d1)
        # W2 is [D2, D1]: load the transpose of its rows `cols` -> [D1, BN]
        w2t = tl.load(w2_ptr + cols[None, :] * D1 + d1[:, None]).to(DT)
        b2 = tl.load(b2_ptr + cols)
        run_max = tl.full([BN], float("-inf"), tl.float32)
        run_idx = tl.zeros([BN], tl.int32)
        run_sum = tl.zeros([BN], tl.float32)
        for p0 in range(0, P, BM):
            rows = p0 + tl.arange(0, BM)
            rmask = rows < P
            xt = tl.load(x_ptr + b * stride_xb + rows[:, None] * stride_xp + ch[None, :],
                         mask=rmask[:, None] & (ch[None, :] < C), other=0.0).to(DT)
            h1 = tl.maximum(tl.dot(xt, w1t) + b1[None, :], 0.0).to(DT)
            h2 = tl.maximum(tl.dot(h1, w2t) + b2[None, :], 0.0)
            h2m = tl.where(rmask[:, None], h2, float("-inf"))
            t_max = tl.max(h2m, axis=0)
            t_idx = tl.argmax(h2m, axis=0).to(tl.int32) + p0
            take = t_max > run_max  # strict: the first maximum over the cloud wins, as torch.max(dim)
            run_idx = tl.where(take, t_idx, run_idx)
            run_max = tl.maximum(run_max, t_max)
            run_sum += tl.sum(tl.where(rmask[:, None], h2, 0.0), axis=0)
        is_max = cols < K
        D2 = tl.num_programs(1) * BN
        tl.store(out_ptr + b * D2 + cols, tl.where(is_max, run_max, run_sum / P))
        tl.store(idx_ptr + b * D2 + cols, run_idx)

    @triton.jit
    def _bwd_kernel(
        x_ptr, w1_ptr, b1_ptr, w2_ptr, b2_ptr, out_ptr, idx_ptr, g_ptr,
        dw2_ptr, db2_ptr, dw1_ptr, db1_ptr,
        B, P, C, K, clouds_per_prog,
        stride_xb, stride_xp,
        D1: tl.constexpr, BN: tl.constexpr, BM: tl.constexpr, CP: tl.constexpr, DT: tl.constexpr,
    ):
        # thread-to-data: program (gi, nb) owns clouds [gi*cpp, gi*cpp + cpp) and output channels
        # [nb*BN, nb*BN + BN) of layer 2; it writes its partial dW2 rows, db2 entries, and its share of
        # dW1 / db1 into slot (gi, nb) of the partial buffers (summed on the host side by torch).
        gi = tl.program_id(0)
        nb = tl.program_id(1)
        NB = tl.num_programs(1)
        D2 = NB * BN
        cols = nb * BN + tl.arange(0, BN)
        ch = tl.arange(0, CP)
        d1 = tl.arange(0, D1)
        w1t = tl.load(w1_ptr + d1[None, :] * C + ch[:, None], mask=ch[:, None] < C, other=0.0).to(DT)
        b1 = tl.load(b1_ptr + d1)
        w2r = tl.load(w2_ptr + cols[:, None] * D1 + d1[None, :])  # [BN, D1] fp32, rows `cols` of W2
        w2r_dt = w2r.to(DT)
        w2t = tl.trans(w2r_dt)  # [D1, BN]
        b2 = tl.load(b2_ptr + cols)
        acc_dw2 = tl.zeros([BN, D1], tl.float32)
        acc_db2 = tl.zeros([BN], tl.float32)
        acc_dw1 = tl.zeros([D1, CP], tl.float32)
        acc_db1 = tl.zeros([D1], tl.float32)
        is_max_block = nb * BN < K
        b_lo = gi * clouds_per_prog
        for bi in range(0, clouds_per_prog):
            b = (b_lo + bi).to(tl.int64)
            if b < B:
                g = tl.load(g_ptr + b * D2 + cols)  # [BN]
                if is_max_block:
                    # sparse: channel c's gradient goes to its argmax point only (zero if the max is 0)
                    mx = tl.load(out_ptr + b * D2 + cols)
                    gm = tl.where(mx > 0.0, g, 0.0)
                    pidx = tl.load(idx_ptr + b * D2 + cols)  # [BN]
                    xr = tl.load(x_ptr + b * stride_xb + pidx[:, None] * stride_xp + ch[None, :],
                                 mask=ch[None, :] < C, other=0.0).to(DT)  # [BN, CP]: row c = x at argmax of c
                    h1r = tl.maximum(tl.dot(xr, w1t) + b1[None, :], 0.0)  # [BN, D1] fp32
                    h1r_dt = h1r.to(DT).to(tl.float32)
                    acc_dw2 += gm[:, None] * h1r_dt
                    acc_db2 += gm
                    dz1 = tl.where(h1r > 0.0, gm[:, None] * w2r_dt.to(tl.float32), 0.0)  # [BN, D1]
                    acc_dw1 += tl.dot(tl.trans(dz1.to(DT)), xr)
                    acc_db1 += tl.sum(dz1, axis=0)
                else:
                    gs = g / P
                    for p0 in range(0, P, BM):
                        rows = p0 + tl.arange(0, BM)
                        rmask = rows < P
                        xt = tl.load(x_ptr + b * stride_xb + rows[:, None] * stride_xp + ch[None, :],
                                     mask=rmask[:, None] & (ch[None, :] < C), other=0.0).to(DT)
                        h1f = tl.maximum(tl.dot(xt, w1t) + b1[None, :], 0.0)
                        h1 = h1f.to(DT)
                        z2 = tl.dot(h1, w2t) + b2[None, :]  # [BM, BN]
                        dz2 = tl.where(rmask[:, None] & (z2 > 0.0), gs[None, :], 0.0)
                        dz2_dt = dz2.to(DT)
                        acc_dw2 += tl.dot(tl.trans(dz2_dt), h1)  # [BN, D1]
                        acc_db2 += tl.sum(dz2, axis=0)
                        dh1 = tl.dot(dz2_dt, w2r_dt)  # [BM, D1]
                        dz1 = tl.where(h1f > 0.0, dh1, 0.0)
                        acc_dw1 += tl.dot(tl.trans(dz1.to(DT)), xt)  # [D1, CP]
                        acc_db1 += tl.sum(dz1, axis=0)
        slot = gi * NB + nb
        tl.store(dw2_ptr + gi * D2 * D1 + cols[:, None] * D1 + d1[None, :], acc_dw2)
        tl.store(db2_ptr + gi * D2 + cols, acc_db2)
        tl.store(dw1_ptr + slot * D1 * CP + d1[:, None] * CP + ch[None, :], acc_dw1)
        tl.store(db1_ptr + slot * D1 + d1, acc_db1)


_DOT_DTYPES = {}
if triton is not None:
    _DOT_DTYPES = {torch.bfloat16: tl.bfloat16, torch.float16: tl.float16, torch.float32: tl.float32}


def gemm_backward(x, w1, b1, w2, b2, out, idx, g, max_channels: int, dot_dtype: torch.dtype = torch.float32,
                  chunk_clouds: int = 1024):
    """Weight gradients of the fused forward through dense GEMMs (cuBLAS on CUDA): the ``"gemm"``
    backward of :func:`fused_point_mlp_pool`, in plain torch.

    The same math as the Triton backward kernel (module doc). A max-pooled channel's gradient goes
    to its argmax point only (``idx``; none where the pooled max is 0): that half runs once for the
    whole batch on the gathered argmax points (``[B, K]`` of them, first layer recomputed there).
    A mean-pooled channel's ``g / P`` goes to every point with ``z2 > 0``: that half loops over
    chunks of ``chunk_clouds`` clouds, each recomputing the first layer and the mean half of the
    second from ``x`` and running four GEMMs over all its points (``z1``, ``z2``, ``dW2``, ``dh1``,
    then ``dW1``) in ``dot_dtype`` (bf16 on CUDA: cuBLAS accumulates in float32 and rounds the
    products to bf16, as autocast does). Small chunks keep one chunk's activations in the L2 cache
    (32 clouds x 2112 points x 256 channels of bf16 are 35 MB) at the price of more launches
    (``train/bench_fused.py --gemm-chunks``). Both halves meet only in ``dW1`` / ``db1``: the
    first layer's ReLU gate is per point, so the two contributions add. Returns
    ``(dw1 [D1, C], db1 [D1], dw2 [D2, D1], db2 [D2])`` float32.
    """
    bsz, p, c = x.shape
    d1, d2, k = w1.shape[0], w2.shape[0], int(max_channels)
    dt = dot_dtype
    dev = x.device
    dw1 = torch.zeros(d1, c, device=dev, dtype=torch.float32)
    db1 = torch.zeros(d1, device=dev, dtype=torch.float32)
    dw2 = torch.zeros(d2, d1, device=dev, dtype=torch.float32)
    db2 = torch.zeros(d2, device=dev, dtype=torch.float32)
    if bsz == 0:
        return dw1, db1, dw2, db2
    g = g.float()
    w1d, b1d = w1.to(dt), b1.to(dt)
    if k:  # max half: sparse, one point per cloud and channel, all clouds at once
        g_max = g[:, :k] * (out[:, :k] > 0)  # [B, K]: the ReLU passes no gradient where the max is 0
        sel = idx[:, :k].long()  # [B, K]
        x_sel = x.gather(1, sel[..., None].expand(bsz, k, c)).to(dt).reshape(bsz * k, c)  # [BK, C]
        h1_sel = _addmm_relu(b1d, x_sel, w1d.t())  # [BK, D1]: the first layer at the argmax points
        dw2[:k] = torch.einsum("bk,bkd->kd", g_max, h1_sel.view(bsz, k, d1).float())
        db2[:k] = g_max.sum(0)
        dh1_sel = (g_max.to(dt)[..., None] * w2[:k].to(dt)[None]).reshape(bsz * k, d1)  # [BK, D1], in dot_dtype
        dz1_sel = torch.ops.aten.threshold_backward(dh1_sel, h1_sel, 0)  # the first layer's ReLU
        dw1 += (dz1_sel.t() @ x_sel).float()
        db1 += dz1_sel.sum(0, dtype=torch.float32)
        del x_sel, h1_sel, dh1_sel, dz1_sel
    if d2 > k:  # mean half: dense, chunk by chunk (nine launches a chunk)
        chunk = max(1, int(chunk_clouds))
        g_mean = (g[:, k:] / p).to(dt)  # [B, D2 - K]
        w2_mean, b2_mean = w2[k:].to(dt), b2[k:].to(dt)
        xd = x.to(dt)  # [B, P, C]: one cast for all chunks
        dw2_mean = torch.zeros(d2 - k, d1, device=dev, dtype=torch.float32)
        n_chunks = -(-bsz // chunk)
        db2_parts = torch.empty(n_chunks, d2 - k, device=dev, dtype=torch.float32)
        db1_parts = torch.empty(n_chunks, d1, device=dev, dtype=torch.float32)
        for i, s in enumerate(range(0, bsz, chunk)):
            b = min(chunk, bsz - s)
            x2 = xd[s : s + b].reshape(b * p, c)
            h1 = _addmm_relu(b1d, x2, w1d.t())  # [bP, D1]
            z2 = torch.addmm(b2_mean, h1, w2_mean.t()).view(b, p, d2 - k)
            # dz2 = g_mean where z2 > 0 (ReLU gate) in one pass: threshold_backward(grad, input, 0)
            dz2 = torch.ops.aten.threshold_backward(g_mean[s : s + b, None, :].expand(b, p, d2 - k), z2, 0)
            del z2
            dz2 = dz2.view(b * p, d2 - k)
            _acc_mm(dw2_mean, dz2.t(), h1)
            torch.sum(dz2, 0, dtype=torch.float32, out=db2_parts[i])
            dz1 = torch.ops.aten.threshold_backward(torch.mm(dz2, w2_mean), h1, 0)  # [bP, D1]
            del dz2, h1
            _acc_mm(dw1, dz1.t(), x2)
            torch.sum(dz1, 0, dtype=torch.float32, out=db1_parts[i])
        dw2[k:] = dw2_mean
        db2[k:] = db2_parts.sum(0)
        db1 += db1_parts.sum(0)
    return dw1, db1, dw2, db2


class _GraphedGemmBackward:
    """:func:`gemm_backward` captured once per input layout in a CUDA graph, then replayed: the
    ``"gemm_graph"`` backward. Small chunks launch nine kernels per chunk (over a thousand per
    backward at 32-cloud chunks); a replay launches none from the host.

    The first call with a new layout runs eagerly (its result is returned; it also warms cuBLAS
    and the ``out_dtype`` probe) and captures a graph over static copies of the inputs. Later
    calls copy the inputs in, replay, and return clones of the outputs (autograd may keep a
    returned gradient as ``.grad``, which the next replay would overwrite). At most ``max_graphs``
    layouts are kept, the least recently used dropped first (PPO's minibatches have one or two
    layouts; a caller that varies its batch size would otherwise hold a graph and its static
    buffers per size). CUDA only; on the CPU it is :func:`gemm_backward` itself."""

    def __init__(self, max_graphs: int = 8) -> None:
        if max_graphs < 1:
            raise ValueError(f"max_graphs must be >= 1, got {max_graphs!r}")
        self.max_graphs = int(max_graphs)
        self._graphs: OrderedDict = OrderedDict()

    def _get(self, key):
        """The entry of ``key`` (marked most recently used) or ``None``."""
        entry = self._graphs.get(key)
        if entry is not None:
            self._graphs.move_to_end(key)
        return entry

    def _put(self, key, entry) -> None:
        """Store ``entry``, dropping the least recently used layouts beyond ``max_graphs``."""
        self._graphs[key] = entry
        self._graphs.move_to_end(key)
        while len(self._graphs) > self.max_graphs:
            self._graphs.popitem(last=False)

    def __call__(self, x, w1, b1, w2, b2, out, idx, g, max_channels: int, dot_dtype: torch.dtype,
                 chunk_clouds: int):
        args = (x, w1, b1, w2, b2, out, idx, g)
        if not x.is_cuda:
            return gemm_backward(*args, max_channels, dot_dtype, chunk_clouds=chunk_clouds)
        key = tuple((tuple(a.shape), a.dtype) for a in args) + (int(max_channels), dot_dtype, int(chunk_clouds),
                                                                 x.device.index)
        entry = self._get(key)
        if entry is None:
            res = gemm_backward(*args, max_channels, dot_dtype, chunk_clouds=chunk_clouds)
            static = [a.detach().clone() for a in args]
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph, capture_error_mode="thread_local"):  # autograd's device thread
                outs = gemm_backward(*static, max_channels, dot_dtype, chunk_clouds=chunk_clouds)
            self._put(key, (graph, static, outs))
            return res
        graph, static, outs = entry
        for dst, src in zip(static, args):
            dst.copy_(src)
        graph.replay()
        return tuple(o.clone() for o in outs)


_graphed_gemm_backward = _GraphedGemmBackward()

_MM_OUT_DTYPE = [True]  # cuBLAS GEMM with a float32 output from bf16 operands (torch.addmm out_dtype)


def _acc_mm(acc: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """``acc += a @ b`` with ``acc`` float32: one GEMM writing float32 on CUDA where torch has
    ``addmm(..., out_dtype=)``, else the product in ``a``'s dtype, then a cast and an add."""
    if a.dtype == acc.dtype:
        acc.addmm_(a, b)
        return
    if a.is_cuda and _MM_OUT_DTYPE[0]:
        try:
            torch.addmm(acc, a, b, out_dtype=acc.dtype, out=acc)
            return
        except (RuntimeError, TypeError):
            _MM_OUT_DTYPE[0] = False
    acc += (a @ b).float()


def _addmm_relu(bias: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``relu(bias + a @ b)``; on CUDA with the ReLU in cuBLASLt's epilogue (one pass over the output)."""
    if a.is_cuda and hasattr(torch, "_addmm_activation"):
        return torch._addmm_activation(bias, a, b)
    return torch.relu(torch.addmm(bias, a, b))


def _check(x, w1, b1, w2, b2, max_channels, block_n):
    if x.dim() != 3:
        raise ValueError(f"points must be [B, P, C], got shape {tuple(x.shape)}")
    d1, c = w1.shape
    d2, d1b = w2.shape
    if x.shape[-1] != c or d1b != d1 or b1.shape != (d1,) or b2.shape != (d2,):
        raise ValueError(f"shape mismatch: x {tuple(x.shape)}, W1 {tuple(w1.shape)}, W2 {tuple(w2.shape)}")
    fused_block_n(d1, d2, max_channels)  # the layout itself (powers of two, halves of 16s)
    if block_n & (block_n - 1) or block_n < 16:
        raise ValueError(f"block_n={block_n}: the fused kernels need powers of two >= 16")
    if max_channels % block_n or (d2 - max_channels) % block_n:
        raise ValueError(f"max_channels={max_channels} and D2={d2} must be multiples of block_n={block_n}")
    if x.requires_grad:
        raise ValueError("the fused PointNet gives no gradient to its input points (observations); "
                         "detach them or use the unfused encoder")
    if x.shape[1] < 1:
        raise ValueError("every cloud needs at least one point")


class _FusedPointMLPPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2, max_channels, dot_dtype, block_m, block_n, clouds_per_prog, warps,
                backward_mode, gemm_chunk):  # all given by fused_point_mlp_pool, its one caller
        _check(x, w1, b1, w2, b2, max_channels, block_n)
        x = x.contiguous() if x.stride(-1) != 1 else x
        w1, b1, w2, b2 = (t.detach().float().contiguous() for t in (w1, b1, w2, b2))
        bsz, p, c = x.shape
        d1, d2 = w1.shape[0], w2.shape[0]
        cp = max(16, triton.next_power_of_2(c))
        out = torch.empty(bsz, d2, device=x.device, dtype=torch.float32)
        idx = torch.empty(bsz, d2, device=x.device, dtype=torch.int32)
        dt = _DOT_DTYPES[dot_dtype]
        if bsz > 0:
            _fwd_kernel[(bsz, d2 // block_n)](
                x, w1, b1, w2, b2, out, idx, p, c, max_channels, x.stride(0), x.stride(1),
                D1=d1, BN=block_n, BM=block_m, CP=cp, DT=dt, num_warps=warps[0])
        ctx.save_for_backward(x, w1, b1, w2, b2, out, idx)
        ctx.cfg = (max_channels, dt, block_m, block_n, clouds_per_prog, cp, warps)
        ctx.backward_mode, ctx.dot_dtype, ctx.gemm_chunk = backward_mode, dot_dtype, gemm_chunk
        ctx.mark_non_differentiable(idx)
        return out

    @staticmethod
    def backward(ctx, g):
        x, w1, b1, w2, b2, out, idx = ctx.saved_tensors
        max_channels, dt, block_m, block_n, cpp, cp, warps = ctx.cfg
        bsz, p, c = x.shape
        d1, d2 = w1.shape[0], w2.shape[0]
        g = g.float().contiguous()
        if ctx.backward_mode in ("gemm", "gemm_graph"):
            bwd = _graphed_gemm_backward if ctx.backward_mode == "gemm_graph" else gemm_backward
            dw1, db1, dw2, db2 = bwd(x, w1, b1, w2, b2, out, idx, g, max_channels, ctx.dot_dtype,
                                     chunk_clouds=ctx.gemm_chunk)
            return (None, dw1, db1, dw2, db2, None, None, None, None, None, None, None, None)
        nb = d2 // block_n
        if cpp is None:  # enough programs to fill a GPU, few enough partials to sum cheaply
            cpp = max(1, -(-bsz // 256))
        groups = max(1, -(-bsz // cpp))
        # every program writes its whole slot: no memset, except for an empty batch (no launch)
        new = torch.empty if bsz > 0 else torch.zeros
        dw2 = new(groups, d2, d1, device=x.device, dtype=torch.float32)
        db2 = new(groups, d2, device=x.device, dtype=torch.float32)
        dw1 = new(groups, nb, d1, cp, device=x.device, dtype=torch.float32)
        db1 = new(groups, nb, d1, device=x.device, dtype=torch.float32)
        if bsz > 0:
            _bwd_kernel[(groups, nb)](
                x, w1, b1, w2, b2, out, idx, g, dw2, db2, dw1, db1,
                bsz, p, c, max_channels, cpp, x.stride(0), x.stride(1),
                D1=d1, BN=block_n, BM=block_m, CP=cp, DT=dt, num_warps=warps[1])
        return (None, dw1.sum(dim=(0, 1))[:, :c], db1.sum(dim=(0, 1)), dw2.sum(0), db2.sum(0),
                None, None, None, None, None, None, None, None)


BACKWARDS = ("fused", "gemm", "gemm_graph")
"""The backward modes of :func:`fused_point_mlp_pool`."""


def check_backward(backward: str, gemm_chunk: int) -> None:
    """A clear error for a backward mode not in :data:`BACKWARDS` or a chunk below one cloud."""
    if backward not in BACKWARDS:
        raise ValueError(f"backward must be one of {list(BACKWARDS)}, got {backward!r}")
    if int(gemm_chunk) < 1:
        raise ValueError(f"gemm_chunk must be >= 1 cloud, got {gemm_chunk!r}")


def fused_point_mlp_pool(x: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                         b2: torch.Tensor, max_channels: int, *, dot_dtype: torch.dtype | None = None,
                         block_m: int = 32, block_n: int = 64, clouds_per_prog: int | None = None,
                         num_warps: tuple[int, int] = (4, 4), backward: str = "fused",
                         gemm_chunk: int = GEMM_CHUNK) -> torch.Tensor:
    """Two ReLU per-point layers + max/mean pooling, fused: ``[B, P, C] -> [B, D2]`` float32.

    Args:
        x: points ``[B, P, C]`` (float32 or bf16, no gradient).
        w1, b1: first layer, ``[D1, C]`` and ``[D1]`` (``nn.Linear`` layout). w2, b2: ``[D2, D1]``, ``[D2]``.
        max_channels: channels ``[:max_channels]`` are max-pooled, the rest mean-pooled.
        dot_dtype: operand dtype of the GEMMs (float32 accumulation): bf16 by default on CUDA,
            float32 on the CPU interpreter (which has no bf16 dot).
        block_m: points per tile. block_n: layer-2 channels per program (divides both pooled halves).
            The defaults (32, 64, 4 + 4 warps) were the fastest of the session-6 sweep on an H200 at
            4092 x 2112 points (`train/bench_fused.py`: 6.5 ms forward, 31.3 ms forward + backward).
        clouds_per_prog: clouds reduced by one backward program (default: enough for ~256 groups).
        num_warps: warps per program of the forward and the backward kernel.
        backward: ``"fused"`` (the Triton backward kernel) or ``"gemm"`` (:func:`gemm_backward`:
            dense cuBLAS GEMMs per chunk of clouds, the fused forward's argmax for the max half) or
            ``"gemm_graph"`` (the same, replayed from a CUDA graph per input layout: :class:`_GraphedGemmBackward`).
        gemm_chunk: clouds per chunk of the ``"gemm"`` backward's mean half (default :data:`GEMM_CHUNK`).
    """
    ok, why = fused_available(x.device)  # also says when triton is missing
    if not ok:
        raise RuntimeError(why)
    if dot_dtype is None:
        dot_dtype = torch.bfloat16 if x.is_cuda else torch.float32
    if dot_dtype not in _DOT_DTYPES:
        raise ValueError(f"dot_dtype must be one of {list(_DOT_DTYPES)}, got {dot_dtype}")
    check_backward(backward, gemm_chunk)
    return _FusedPointMLPPool.apply(x, w1, b1, w2, b2, int(max_channels), dot_dtype, int(block_m),
                                    int(block_n), clouds_per_prog, tuple(int(w) for w in num_warps), backward,
                                    int(gemm_chunk))
