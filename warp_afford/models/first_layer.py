"""The policy PointNet's first per-point layer, ``relu(x @ W^T + b)`` over few input channels, as two
memory-bound Triton kernels (forward, weight gradient) behind one autograd-aware torch op.

With ``C = 9`` input channels (xyz centred, mask, affordance, finger flag, cloud mean) and ``D = 256``
outputs, the layer has almost no FLOPs but writes a ``[B*P, D]`` activation: 8.8 GB in bf16 for an
8184-cloud minibatch of 2112 points. Unfused (``torch.compile``), its forward is a cuBLAS GEMM with
``K = 9`` that writes the pre-activation and a separate ReLU pass that reads and writes it again
(~10.8 ms on an H100), and its backward a threshold pass (reads the incoming gradient and the
activation, writes the pre-activation's gradient) and a split-K GEMM that reads that again
(~11.4 ms; session 46's profile, ``docs/results/raw/session46/encoder/prof.txt``). Here:

- forward: one pass that reads ``x`` and writes ``h = relu(x @ W^T + b)`` (``[N, D]``, the output
  dtype: bf16 under autocast);
- weight gradient: one pass that reads the incoming gradient ``dh`` and ``x`` (the ReLU mask
  recomputed from ``x W^T + b``, the default, or read from the saved ``h``: :data:`WGRAD_MASK`) and
  accumulates ``dW = (dh * (z > 0))^T x`` and ``db`` per program (partials summed by torch:
  deterministic, no atomics). ``x`` gets no gradient: it is an observation.

The dot products run on the tensor cores in the dot dtype (``DT``: the output dtype on CUDA, so bf16
inputs with float32 accumulation, which is what autocast does to the ``nn.Linear``); Triton's CPU
interpreter (``TRITON_INTERPRET=1``, the tests) has no bf16 dot and uses float32. Where Triton cannot
run (a plain CPU tensor) the op is the torch reference, :func:`reference_first_layer`.
"""

from __future__ import annotations

import torch

from warp_afford.models.fused_pointnet import _DOT_DTYPES, triton_runs_on

try:
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - exercised where triton is absent
    triton = None
    tl = None

__all__ = ["first_layer_relu", "reference_first_layer", "first_layer_available", "configure", "config",
           "BM", "WGRAD_BM", "BD", "MAX_ROW_PROGRAMS", "FWD_WARPS", "WGRAD_WARPS", "WGRAD_MASK", "WGRAD_SUM"]

BM = 64
"""Rows (points) per tile of the forward kernel."""
WGRAD_BM = 64
"""Rows (points) per tile of the weight-gradient kernel."""
BD = 128
"""Output channels per program of both kernels (``D`` must be a multiple)."""
MAX_ROW_PROGRAMS = 1024
"""Row programs of the weight-gradient kernel at most (each walks a contiguous range of rows and
writes one ``[CP, BD]`` partial per channel block; 1024 x 16 x 256 float32 = 16 MB at D = 256)."""
FWD_WARPS = 4
"""Warps per program of the forward kernel."""
WGRAD_WARPS = 4
"""Warps per program of the weight-gradient kernel."""
WGRAD_MASK = "recompute"
"""Where the weight-gradient kernel takes the ReLU's mask from: ``"saved"`` (reads the forward's
activation ``h``) or ``"recompute"`` (recomputes ``x W^T + b`` from ``x``, as the forward does: reads
only the incoming gradient, 8.8 GB less at 8184 x 2112 in bf16). H200, session 47, the encoder's
critical fwd+bwd at 8184 x 2112: 30.6 ms ``"recompute"`` against 31.4 ms ``"saved"``; 8 weight-gradient
warps 35.9 ms, ``MAX_ROW_PROGRAMS=4096`` 30.6 ms, ``WGRAD_SUM="fma"`` 55.8-73.8 ms. The module
attributes are what ``train/bench_compile_sizes.py --first-layer-configs`` sweeps."""
WGRAD_MASKS = ("saved", "recompute")
WGRAD_SUM = "dot"
"""How the weight-gradient kernel sums ``dz^T x`` over a tile: ``"dot"`` (a ``[CP, BM] x [BM, BD]``
tensor-core dot, which moves both operands through shared memory every tile) or ``"fma"`` (float32
multiply-adds into a ``[CP, BM, BD]`` accumulator, reduced once at the end: no layout change in the
loop; use a small ``WGRAD_BM``, 8 or 16, to bound its registers). ``"fma"`` was 1.8-2.4x slower than
``"dot"`` (H200, session 47, see :data:`WGRAD_MASK`): an option, not the default."""
WGRAD_SUMS = ("dot", "fma")


def first_layer_available(device: torch.device | str) -> tuple[bool, str]:
    """Whether the Triton kernels can run for tensors on ``device``: (ok, reason when not)."""
    return triton_runs_on(device, "the first-layer kernels run")


def reference_first_layer(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """Plain-torch twin: ``relu(x @ w^T + b)`` with inputs rounded to ``out_dtype`` (as autocast does)."""
    return torch.relu(torch.nn.functional.linear(x.to(out_dtype), w.to(out_dtype), b.to(out_dtype)))


def _cp(c: int) -> int:
    """Input channels padded for the dot (>= 16, a power of two; as the fused kernels pad them)."""
    return max(16, triton.next_power_of_2(int(c)))


if triton is not None:

    @triton.jit
    def _fwd_kernel(x_ptr, w_ptr, b_ptr, h_ptr, N, C, D,
                    BM: tl.constexpr, BD: tl.constexpr, CP: tl.constexpr, DT: tl.constexpr):
        # thread-to-data: program (pm, pd) owns rows [pm*BM, pm*BM + BM) and channels [pd*BD, pd*BD + BD)
        pm = tl.program_id(0).to(tl.int64)  # 64-bit offsets: N * D passes 2**31 at ~8k clouds of 2112 points
        pd = tl.program_id(1)
        rows = pm * BM + tl.arange(0, BM)
        cols = pd * BD + tl.arange(0, BD)
        ch = tl.arange(0, CP)
        rmask = rows < N
        xt = tl.load(x_ptr + rows[:, None] * C + ch[None, :], mask=rmask[:, None] & (ch[None, :] < C), other=0.0)
        wt = tl.load(w_ptr + cols[None, :] * C + ch[:, None], mask=ch[:, None] < C, other=0.0)  # W^T: [CP, BD]
        b = tl.load(b_ptr + cols).to(h_ptr.dtype.element_ty).to(tl.float32)
        z = tl.dot(xt.to(h_ptr.dtype.element_ty).to(DT), wt.to(h_ptr.dtype.element_ty).to(DT)) + b[None, :]
        tl.store(h_ptr + rows[:, None] * D + cols[None, :], tl.maximum(z, 0.0).to(h_ptr.dtype.element_ty),
                 mask=rmask[:, None])

    @triton.jit
    def _wgrad_kernel(x_ptr, w_ptr, b_ptr, h_ptr, dh_ptr, dw_ptr, db_ptr, N, C, D, rows_per_prog,
                      BM: tl.constexpr, BD: tl.constexpr, CP: tl.constexpr, DT: tl.constexpr,
                      MASK_FROM_X: tl.constexpr, FMA: tl.constexpr):
        # thread-to-data: program (pg, pd) owns rows [pg*rpp, pg*rpp + rpp) and channels [pd*BD, pd*BD + BD);
        # it writes its partial dW^T [CP, BD] and db [BD] into slot pg of the partial buffers
        pg = tl.program_id(0).to(tl.int64)
        pd = tl.program_id(1)
        cols = pd * BD + tl.arange(0, BD)
        ch = tl.arange(0, CP)
        acc_w = tl.zeros([CP, BD], tl.float32)
        acc_3 = tl.zeros([CP, BM, BD] if FMA else [1, 1, 1], tl.float32)  # FMA: per-row sums, reduced at the end
        acc_b = tl.zeros([BD], tl.float32)
        if MASK_FROM_X:  # the forward's W^T and bias, rounded as the forward rounds them
            wt = tl.load(w_ptr + cols[None, :] * C + ch[:, None], mask=ch[:, None] < C, other=0.0)
            wt = wt.to(h_ptr.dtype.element_ty).to(DT)
            b = tl.load(b_ptr + cols).to(h_ptr.dtype.element_ty).to(tl.float32)
        lo = pg * rows_per_prog
        for r0 in range(0, rows_per_prog, BM):
            rows = lo + r0 + tl.arange(0, BM)
            rmask = rows < N
            off = rows[:, None] * D + cols[None, :]
            dh = tl.load(dh_ptr + off, mask=rmask[:, None], other=0.0).to(tl.float32)
            xt = tl.load(x_ptr + rows[:, None] * C + ch[None, :], mask=rmask[:, None] & (ch[None, :] < C), other=0.0)
            xt = xt.to(h_ptr.dtype.element_ty).to(DT)
            if MASK_FROM_X:  # z = x W^T + b as in the forward kernel: relu(z) > 0 exactly where z > 0
                alive = (tl.dot(xt, wt) + b[None, :]) > 0.0
            else:  # h is 0 exactly where the ReLU cut
                alive = tl.load(h_ptr + off, mask=rmask[:, None], other=0.0) > 0.0
            dz = tl.where(alive & rmask[:, None], dh, 0.0)  # [BM, BD]
            dz_r = dz.to(h_ptr.dtype.element_ty).to(tl.float32)  # rounded as the dot's operand would be
            if FMA:  # no dot: float32 multiply-adds into [CP, BM, BD], no layout change per tile
                acc_3 += tl.trans(xt.to(tl.float32))[:, :, None] * dz_r[None, :, :]
            else:
                acc_w += tl.dot(tl.trans(xt), dz_r.to(DT))  # [CP, BD]
            acc_b += tl.sum(dz, axis=0)
        if FMA:
            acc_w = tl.sum(acc_3, axis=1)
        tl.store(dw_ptr + pg * CP * D + ch[:, None] * D + cols[None, :], acc_w)
        tl.store(db_ptr + pg * D + cols, acc_b)


def _dot_dtype(dtype: torch.dtype, device: torch.device):
    if device.type != "cuda":  # the interpreter has no half-precision dot
        return tl.float32
    return _DOT_DTYPES[dtype]


def _check(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> None:
    if x.shape[-1] != w.shape[1] or w.shape[0] != b.shape[0]:
        raise ValueError(f"first layer: x [..., {x.shape[-1]}], W {tuple(w.shape)}, b {tuple(b.shape)} do not fit")
    if w.shape[0] % BD:
        raise ValueError(f"first layer: {w.shape[0]} output channels; the kernels need a multiple of {BD}")


def _fwd_triton(x2: torch.Tensor, w: torch.Tensor, b: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    N, C = x2.shape
    D = w.shape[0]
    h = torch.empty((N, D), device=x2.device, dtype=out_dtype)
    if N:
        _fwd_kernel[(triton.cdiv(N, BM), D // BD)](x2, w.contiguous(), b.contiguous(), h, N, C, D,
                                                   BM=BM, BD=BD, CP=_cp(C), DT=_dot_dtype(out_dtype, x2.device),
                                                   num_warps=FWD_WARPS)
    return h


def _wgrad_triton(x2: torch.Tensor, w: torch.Tensor, b: torch.Tensor, h2: torch.Tensor,
                  dh2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    N, C = x2.shape
    D = h2.shape[1]
    cp = _cp(C)
    tiles = triton.cdiv(max(N, 1), WGRAD_BM)
    progs = min(tiles, MAX_ROW_PROGRAMS)
    rpp = triton.cdiv(tiles, progs) * WGRAD_BM  # rows per program, whole tiles
    progs = triton.cdiv(max(N, 1), rpp)
    dw = torch.empty((progs, cp, D), device=x2.device, dtype=torch.float32)
    db = torch.empty((progs, D), device=x2.device, dtype=torch.float32)
    _wgrad_kernel[(progs, D // BD)](x2, w.contiguous(), b.contiguous(), h2, dh2.contiguous(), dw, db, N, C, D, rpp,
                                    BM=WGRAD_BM, BD=BD, CP=cp, DT=_dot_dtype(h2.dtype, x2.device),
                                    MASK_FROM_X=WGRAD_MASK == "recompute", FMA=WGRAD_SUM == "fma",
                                    num_warps=WGRAD_WARPS)
    return dw.sum(0)[:C].t().contiguous(), db.sum(0)


@torch.library.custom_op("warp_afford::first_layer_relu", mutates_args=())
def _first_layer_op(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    x2 = x.reshape(-1, x.shape[-1]).contiguous()
    if first_layer_available(x.device)[0]:
        h = _fwd_triton(x2, w, b, out_dtype)
    else:
        h = reference_first_layer(x2, w, b, out_dtype)
    return h.reshape(*x.shape[:-1], w.shape[0])


@_first_layer_op.register_fake
def _(x, w, b, out_dtype):
    return x.new_empty((*x.shape[:-1], w.shape[0]), dtype=out_dtype)


@torch.library.custom_op("warp_afford::first_layer_relu_wgrad", mutates_args=())
def _wgrad_op(x: torch.Tensor, h: torch.Tensor, dh: torch.Tensor, w: torch.Tensor,
              b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x2 = x.reshape(-1, x.shape[-1]).contiguous()
    h2 = h.reshape(-1, h.shape[-1])
    dh2 = dh.reshape(-1, dh.shape[-1])
    if first_layer_available(x.device)[0]:
        dw, db = _wgrad_triton(x2, w, b, h2.contiguous(), dh2)
    else:  # the same rounding as the kernels: dz and x in h's dtype, float32 sums
        acc = torch.promote_types(h2.dtype, torch.float32)
        dz = torch.where(h2 > 0, dh2.to(h2.dtype), torch.zeros((), dtype=h2.dtype, device=h2.device)).to(acc)
        dw = dz.t() @ x2.to(h2.dtype).to(acc)
        db = dz.sum(0)
    return dw.to(w.dtype), db.to(w.dtype)


@_wgrad_op.register_fake
def _(x, h, dh, w, b):
    return w.new_empty(w.shape), w.new_empty(w.shape[:1])


def _setup(ctx, inputs, output):
    x, w, b, _ = inputs
    ctx.save_for_backward(x, output, w, b)


def _backward(ctx, dh):
    x, h, w, b = ctx.saved_tensors
    dw, db = _wgrad_op(x, h, dh, w, b)
    return None, dw, db, None


def config() -> dict:
    """The kernels' launch settings now (the module attributes)."""
    return dict(BM=BM, WGRAD_BM=WGRAD_BM, BD=BD, MAX_ROW_PROGRAMS=MAX_ROW_PROGRAMS, FWD_WARPS=FWD_WARPS,
                WGRAD_WARPS=WGRAD_WARPS, WGRAD_MASK=WGRAD_MASK, WGRAD_SUM=WGRAD_SUM)


def configure(**settings) -> dict:
    """Set launch settings (``BM``, ``WGRAD_BM``, ``BD``, ``MAX_ROW_PROGRAMS``, ``FWD_WARPS``,
    ``WGRAD_WARPS``, ``WGRAD_MASK``, ``WGRAD_SUM``) and return the previous ones; ValueError naming a
    bad key or value. The same math for every setting (the tile shapes change only the order of
    float32 sums)."""
    old = config()
    bad = [k for k in settings if k not in old]
    if bad:
        raise ValueError(f"first-layer kernels: unknown settings {bad}; known: {sorted(old)}")
    new = {**old, **settings}
    for k, choices in (("WGRAD_MASK", WGRAD_MASKS), ("WGRAD_SUM", WGRAD_SUMS)):
        if new[k] not in choices:
            raise ValueError(f"{k}={new[k]!r}: give one of {choices}")
    for k in ("BM", "WGRAD_BM", "BD", "MAX_ROW_PROGRAMS", "FWD_WARPS", "WGRAD_WARPS"):
        v = new[k]
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{k}={v!r}: give an integer >= 1")
        if k != "MAX_ROW_PROGRAMS" and v & (v - 1):
            raise ValueError(f"{k}={v}: give a power of two")
    least = {"BM": 16, "BD": 16, "WGRAD_BM": 16 if new["WGRAD_SUM"] == "dot" else 8}
    for k, m in least.items():
        if new[k] < m:
            raise ValueError(f"{k}={new[k]}: the {'dots need' if m == 16 else 'fma sums need'} tiles of at least {m}")
    globals().update(new)
    return old


_first_layer_op.register_autograd(_backward, setup_context=_setup)


def first_layer_relu(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, out_dtype: torch.dtype | None = None) -> torch.Tensor:
    """``relu(x @ w^T + b)``: ``x [..., C]`` (float32 observations; no gradient), ``w [D, C]``, ``b [D]``
    (float32 parameters) -> ``[..., D]`` in ``out_dtype`` (default: the CUDA autocast dtype where
    autocast is on, else ``x``'s dtype). Gradients reach ``w`` and ``b`` only."""
    _check(x, w, b)
    if out_dtype is None:
        out_dtype = torch.get_autocast_dtype("cuda") if (x.is_cuda and torch.is_autocast_enabled("cuda")) else x.dtype
    if x.requires_grad:
        raise ValueError("first_layer_relu: x must not require a gradient (the points are observations)")
    return _first_layer_op(x, w, b, out_dtype)
