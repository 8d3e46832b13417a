"""PointNet encoder of the manipulation policy (reference: "per-point 1x1 layers [., 256, 256],
max-pool (128 ch) + mean-pool (128 ch), MLP -> 128-d").

Reading used here (consistent with the reference implementation's "max/mean mix" aggregation):

1. optional ``subtract_mean_coords``: the xyz channels (the first 3) are replaced by ``xyz - mean(xyz)``
   and the cloud mean is appended as 3 extra channels (so absolute position is still available);
2. per-point MLP ``[C(+3), 256, 256]`` (= 1x1 convolutions, implemented as ``nn.Linear`` on the last axis),
   activation after every layer;
3. the 256 per-point channels are split: channels ``[:128]`` are max-pooled over the points and channels
   ``[128:]`` mean-pooled -> 256-d global vector;
4. global MLP ``256 -> 256 -> 128`` with activation after every layer -> 128-d feature.

Input ``[B, P, C]`` -> output ``[B, output_dim]``; invariant to the order of the points.
"""

from __future__ import annotations

import weakref
from typing import Sequence

import torch
import torch.nn as nn

__all__ = ["PointNetEncoder", "PlainPointNetEncoder", "pooled_critical", "MAX_BACKWARDS", "COMPILE_MODES"]

MAX_BACKWARDS = ("dense", "critical")
"""``PointNetEncoder(max_backward=...)`` choices."""

COMPILE_MODES = (None, "max-autotune-no-cudagraphs")
"""``PointNetEncoder(compile_mode=...)`` choices: inductor's default, or its Triton GEMM templates with
the elementwise work fused into their epilogues (autotuned at the first call of each batch size).
The modes that capture CUDA graphs are left out: a replayed graph overwrites its outputs, which the
actor-critic's output reuse and the padded mini-batches keep."""


def _activation(name: str) -> nn.Module:
    table = {
        "relu": nn.ReLU,
        "elu": nn.ELU,
        "selu": nn.SELU,
        "gelu": nn.GELU,
        "lrelu": nn.LeakyReLU,
        "tanh": nn.Tanh,
        "swish": nn.SiLU,
    }
    if name.lower() not in table:
        raise ValueError(f"unknown activation '{name}'")
    return table[name.lower()]()


def _centre_xyz(points: torch.Tensor) -> torch.Tensor:
    """``[B, P, C] -> [B, P, C + 3]``: xyz (channels 0..2) minus the cloud mean, the other channels, the mean."""
    xyz = points[..., :3]
    mean = xyz.mean(dim=-2, keepdim=True)
    return torch.cat([xyz - mean, points[..., 3:], mean.expand_as(xyz)], dim=-1)


def _pool_halves(feat: torch.Tensor, k: int) -> torch.Tensor:
    """``[B, P, D] -> [B, D]``: channels ``[:k]`` max-pooled over the points, the rest mean-pooled."""
    return torch.cat([feat[..., :k].amax(dim=-2), feat[..., k:].mean(dim=-2)], dim=-1)


def compile_bucket(batch: int) -> int:
    """The batch size a new compiled graph of the encoder is opened at for ``batch`` clouds: rounded up
    to a multiple of ``2 ** (floor(log2(batch)) - 6)`` (at most 1/64 extra rows; 8184 -> 8192,
    8200 -> 8320, 64 -> 64). :meth:`PointNetEncoder.compiled_size` first reuses a graph already
    compiled for up to 1/16 more rows, so mini-batches that lost a few broken rows run at one
    compiled size (``dynamic=False`` compiles one graph per size and falls back to eager after
    torch's recompile limit)."""
    if batch <= 64:
        return max(int(batch), 0)
    m = 1 << (int(batch).bit_length() - 1 - 6)
    return -(-int(batch) // m) * m


def _mlp(in_dim: int, dims: Sequence[int], activation: str, inplace: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for d in dims:
        act = _activation(activation)
        if inplace and hasattr(act, "inplace"):
            act.inplace = True  # [B, P, 256] per-point activations: one tensor less to write and keep
        layers += [nn.Linear(in_dim, int(d)), act]
        in_dim = int(d)
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """Shared-weight per-point MLP + max/mean pooling + global MLP.

    Args:
        in_channels: channels per point ``C`` (e.g. xyz, part mask, affordance, finger flag -> 6).
        point_dims: per-point layer widths (reference ``(256, 256)``).
        max_channels: how many of the last per-point channels are max-pooled (first ones); the rest are
            mean-pooled (reference 128 + 128). ``max_channels == point_dims[-1]`` gives a plain max-pool PointNet.
        global_dims: hidden widths of the global MLP (reference ``(256,)``).
        output_dim: feature size (reference 128).
        activation: activation of every layer (also after the last one).
        subtract_mean_coords: centre xyz (channels 0..2) and append the mean as 3 extra channels.
        precision: ``"fp32"`` or ``"bf16"`` (the per-point MLP and pooling under bf16 autocast on CUDA;
            the output is float32; on the CPU the encoder always runs in float32).
        compile: run the per-point MLP + pooling through ``torch.compile`` (fuses the elementwise
            work and the pooling reductions: training step 3.1x faster than eager bf16 on an H100,
            ``train/bench_policy.py``; ``train/run.py`` turns it on for CUDA). If the first call fails
            to compile (no Triton / C compiler), a warning says so and the encoder runs eagerly.
        fused: run the per-point MLP + pooling as the fused Triton kernels of
            :mod:`warp_afford.models.fused_pointnet` (no per-point activations in memory; needs ReLU,
            two per-point layers and CUDA). Where they cannot run (no Triton, CPU input, another
            layout) a warning says why once and ``compile`` / eager is used instead.
        fused_bwd_warps: warps per program of the fused backward kernel (4 or 8; ``train/bench_fused.py``
            times both).
        fused_backward: the fused path's backward, ``"fused"`` (Triton kernel), ``"gemm"``
            (dense cuBLAS GEMMs per chunk of clouds: :func:`warp_afford.models.fused_pointnet.gemm_backward`)
            or ``"gemm_graph"`` (the same, replayed from a CUDA graph per minibatch layout).
        gemm_chunk: clouds per chunk of the ``"gemm"`` / ``"gemm_graph"`` backward (``None``:
            :data:`warp_afford.models.fused_pointnet.GEMM_CHUNK`).
        max_backward: how the compiled / eager encoder records the max-pooled half's gradient where one
            is recorded (the PPO update): ``"dense"`` (autograd through the whole ``[B, P, max_channels]``
            block of the last per-point layer) or ``"critical"`` (:func:`pooled_critical`: that block
            runs without a gradient to find each channel's argmax point, and only those ``max_channels``
            points per cloud are recomputed with one; same output and weight gradients, one third
            fewer FLOPs in the last per-point layer's forward + backward). No effect where no gradient
            is recorded, nor on the fused kernels (their backward already sends a max channel's
            gradient to its argmax point only).
        compile_mode: ``torch.compile`` mode of ``compile=True``, one of :data:`COMPILE_MODES` (``None``:
            inductor's default).
        first_layer_kernel: run the first per-point layer (``relu(x W1^T + b1)``, ``C`` inputs) of the
            compiled / eager encoder as :func:`warp_afford.models.first_layer.first_layer_relu`: one
            memory pass forward and one for the weight gradient, where unfused it is a ``K = C`` GEMM plus
            a ReLU pass forward and a threshold pass plus a split-K GEMM backward. Needs ReLU, a first
            width that is a multiple of 128 and CUDA (a warning says once where it cannot run, and
            ``nn.Linear`` runs: same math). Off by default here; ``train/run.py`` turns it on, with
            ``max_backward="critical"``, on CUDA at minibatches of its ``FAST_UPDATE_MINIBATCH`` samples or
            more (1.24-1.30x per training iteration at 4092 envs, H200, session 47).
        fused_inference: use the fused kernels only where no gradient is recorded (acting, values
            for the returns: rsl-rl runs them under ``torch.inference_mode``), and ``compile`` /
            eager for the PPO update. The fused forward is 1.5-2x faster than the compiled one
            (H100, ``train/bench_fused.py``). Both round bf16 differently (relative output error vs
            float32 3.4e-3 fused, 5.0e-3 compiled), so the update sees slightly different features
            from the ones the actions were drawn with.

    Attributes:
        reuse_last: set by models that share this encoder (actor and critic): a call with the very
            tensor object of the previous call, the same grad mode and unchanged weights returns the
            previous output instead of recomputing it (rsl-rl evaluates actor then critic on the same
            observations, in acting and in the update). One-shot: the second call consumes it.
    """

    compile_backend: str = "inductor"
    """``torch.compile`` backend of ``compile=True`` (tests count Dynamo's graphs with ``"eager"``)."""

    compile_mode: str | None = None
    """``torch.compile`` mode of ``compile=True`` (the ``compile_mode`` argument; ``None``: inductor's
    default). ``train/bench_compile_sizes.py`` sets any mode here, the CUDA-graph ones included."""

    output_channels = None  # flat output, mirrors rsl-rl's CNN attribute

    def __init__(
        self,
        in_channels: int,
        point_dims: Sequence[int] = (256, 256),
        max_channels: int = 128,
        global_dims: Sequence[int] = (256,),
        output_dim: int = 128,
        activation: str = "relu",
        subtract_mean_coords: bool = True,
        precision: str = "fp32",
        compile: bool = False,
        fused: bool = False,
        fused_inference: bool = False,
        fused_backward: str = "fused",
        fused_bwd_warps: int = 4,
        gemm_chunk: int | None = None,
        max_backward: str = "dense",
        compile_mode: str | None = None,
        first_layer_kernel: bool = False,
    ) -> None:
        super().__init__()
        if max_backward not in MAX_BACKWARDS:
            raise ValueError(f"max_backward must be one of {MAX_BACKWARDS}, got {max_backward!r}")
        if compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {compile_mode!r}")
        self.compile_mode = compile_mode
        self.max_backward = max_backward
        from warp_afford.models.fused_pointnet import GEMM_CHUNK, check_backward

        gemm_chunk = GEMM_CHUNK if gemm_chunk is None else gemm_chunk
        check_backward(fused_backward, gemm_chunk)
        self.fused_backward = fused_backward
        self.gemm_chunk = int(gemm_chunk)
        if fused_bwd_warps not in (4, 8):
            raise ValueError(f"fused_bwd_warps must be 4 or 8, got {fused_bwd_warps!r}")
        self.fused_bwd_warps = int(fused_bwd_warps)
        self.compile = bool(compile)
        self.fused = bool(fused)
        self.fused_inference = bool(fused_inference)
        self._fused_warned = False
        self._fused_checked = False
        self._compiled = None
        self._compiled_sizes: set[int] = set()
        """Batch sizes the compiled encoder has run at (see :meth:`compiled_size`)."""
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        self.precision = precision
        self.reuse_last = False
        self._last = None
        if not point_dims:
            raise ValueError("point_dims must not be empty")
        last = int(point_dims[-1])
        if not 0 <= max_channels <= last:
            raise ValueError(f"max_channels must be in [0, {last}]")
        if subtract_mean_coords and in_channels < 3:
            raise ValueError("subtract_mean_coords needs xyz in the first 3 channels")
        self.in_channels = int(in_channels)
        self.activation = activation.lower()
        self.subtract_mean_coords = bool(subtract_mean_coords)
        self.max_channels = int(max_channels)
        self.output_dim = int(output_dim)
        self.point_mlp = _mlp(self.in_channels + (3 if subtract_mean_coords else 0), point_dims, activation, inplace=True)
        self.first_layer_kernel = bool(first_layer_kernel)
        self._first_layer_warned = False
        if self.first_layer_kernel:
            from warp_afford.models.first_layer import BD

            if self.activation != "relu" or len(point_dims) < 2 or int(point_dims[0]) % BD:
                raise ValueError(f"first_layer_kernel: the kernels implement a ReLU first layer of a multiple of {BD} "
                                 f"channels followed by more per-point layers; got activation {activation!r}, "
                                 f"point_dims {tuple(point_dims)}")
        self.global_mlp = _mlp(last, [*global_dims, output_dim], activation)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``[B, P, C] -> [B, output_dim]``."""
        if not self.reuse_last:
            return self._encode(points)
        key = (torch.is_grad_enabled(), torch.is_inference_mode_enabled(), self.training,
               tuple(p._version for p in self.parameters()))
        last, self._last = self._last, None
        if last is not None and last[0]() is points and last[1] == key:
            return last[2]
        out = self._encode(points)
        self._last = (weakref.ref(points), key, out)
        return out

    def _encode(self, points: torch.Tensor) -> torch.Tensor:
        if self.precision == "bf16" and points.is_cuda:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                pooled = self._pooled(points)
            return self.global_mlp(pooled.float())
        return self.global_mlp(self._pooled(points))

    def _pooled(self, points: torch.Tensor) -> torch.Tensor:
        if self.fused or (self.fused_inference and not torch.is_grad_enabled()):
            why = self._fused_blocker(points)
            if not why:
                return self._pooled_fused(points)
            if not self._fused_warned:
                import warnings

                warnings.warn(f"fused PointNet kernels not used: {why}; running the "
                              f"{'compiled' if self.compile else 'eager'} encoder (same math)")
                self._fused_warned = True
        if self.compile:
            B = points.shape[0]
            Bp = self.compiled_size(B)
            self._compiled_sizes.add(Bp)
            if Bp != B:  # mini-batches less a few broken rows run at an already-compiled size
                pad = points.new_zeros((Bp - B, *points.shape[1:]))
                return self._pooled_compiled(torch.cat([points, pad]))[:B]  # clouds pool independently
            return self._pooled_compiled(points)
        return self._pooled_eager(points)

    def compiled_size(self, batch: int) -> int:
        """The batch size the compiled encoder runs ``batch`` clouds at (zero rows pad the rest; clouds
        pool independently, so the padding changes no output or gradient): the smallest size already
        compiled within ``batch + batch // 16``, else a new graph at :func:`compile_bucket`."""
        fits = [S for S in self._compiled_sizes if batch <= S <= batch + batch // 16]
        return min(fits) if fits else compile_bucket(batch)

    def _pooled_compiled(self, points: torch.Tensor) -> torch.Tensor:
        if self._compiled is not None:
            return self._compiled(points)
        mode = {} if self.compile_mode is None else {"mode": self.compile_mode}
        compiled = torch.compile(self._pooled_eager, dynamic=False, backend=self.compile_backend, **mode)
        try:
            out = compiled(points)  # the first call compiles: a missing toolchain fails here
        except Exception as exc:
            import warnings

            warnings.warn(f"torch.compile of the policy PointNet failed ({type(exc).__name__}: "
                          f"{str(exc)[:200]}); running it eagerly (same math, about 3x slower to train "
                          "on a GPU; pass --no-compile-policy to silence)")
            self.compile = False
            return self._pooled_eager(points)
        self._compiled = compiled
        return out

    def _pooled_eager(self, points: torch.Tensor) -> torch.Tensor:
        kernel = self._first_layer_on(points)
        if self.max_backward == "critical" and self.max_channels > 0 and torch.is_grad_enabled():
            return pooled_critical(self, points, first_layer_kernel=kernel)
        if not kernel:
            return PlainPointNetEncoder.pooled(self, points)
        if self.subtract_mean_coords:
            points = _centre_xyz(points)
        last, act = list(self.point_mlp)[-2:]
        return _pool_halves(act(last(_front(self, points, True))), self.max_channels)

    def _first_layer_on(self, points: torch.Tensor) -> bool:
        """Whether the first-layer kernels encode ``points`` (warns once where they are asked for and cannot)."""
        if not self.first_layer_kernel:
            return False
        from warp_afford.models.first_layer import first_layer_available

        ok, why = first_layer_available(points.device)
        if not ok and not self._first_layer_warned:
            import warnings

            warnings.warn(f"first-layer kernels not used: {why}; nn.Linear runs (same math)")
            self._first_layer_warned = True
        return ok

    def _fused_blocker(self, points: torch.Tensor) -> str:
        """Why the fused kernels cannot encode ``points`` ('' when they can)."""
        from warp_afford.models.fused_pointnet import fused_available, fused_block_n

        if self.activation != "relu" or len(self.point_mlp) != 4:
            return "they implement two ReLU per-point layers only"
        try:
            fused_block_n(self.point_mlp[0].out_features, self.point_mlp[2].out_features, self.max_channels)
        except ValueError as exc:
            return str(exc)
        if points.requires_grad:
            return "the input points require a gradient"
        ok, why = fused_available(points.device)
        return "" if ok else why

    fused_rtol = 3e-2  # bf16 operands: the eager bf16 path and the fused one round differently

    def _pooled_fused(self, points: torch.Tensor) -> torch.Tensor:
        # Forward only (no gradient recorded, e.g. acting): the wider channel block is faster.
        widest = 64 if torch.is_grad_enabled() else 128
        if not self._fused_checked:
            self._fused_checked = True
            with torch.no_grad():
                sample = points[:64]
                want = self._pooled_eager(sample).float()
                got = self._pooled_fused_impl(sample, widest)
                err = ((got - want).abs().max() / want.abs().max().clamp_min(1e-6)).item()
            if not err <= self.fused_rtol:  # also catches NaN
                import warnings

                warnings.warn(f"fused PointNet kernels disagree with the eager encoder (relative error {err:.3g} > "
                              f"{self.fused_rtol}); running the {'compiled' if self.compile else 'eager'} encoder "
                              "instead (please report this with your GPU and Triton version)")
                self.fused = self.fused_inference = False
                return self._pooled(points)
        return self._pooled_fused_impl(points, widest)

    def _pooled_fused_impl(self, points: torch.Tensor, widest: int = 64) -> torch.Tensor:
        from warp_afford.models.fused_pointnet import fused_block_n, fused_point_mlp_pool

        if self.subtract_mean_coords:
            points = _centre_xyz(points)
        l1, l2 = self.point_mlp[0], self.point_mlp[2]
        dot = torch.bfloat16 if (self.precision == "bf16" and points.is_cuda) else torch.float32
        block_n = fused_block_n(l1.out_features, l2.out_features, self.max_channels, widest=widest)
        return fused_point_mlp_pool(points.float(), l1.weight, l1.bias, l2.weight, l2.bias, self.max_channels,
                                    dot_dtype=dot, block_n=block_n, backward=self.fused_backward,
                                    gemm_chunk=self.gemm_chunk,
                                    num_warps=(4, self.fused_bwd_warps))

    def __getstate__(self):  # copies and pickles never carry the reused output
        state = self.__dict__.copy()
        state["_last"] = None
        state["_compiled"] = None
        state["_compiled_sizes"] = set()
        state["_fused_checked"] = False
        return state


def _front(enc, points: torch.Tensor, first_layer_kernel: bool = False) -> torch.Tensor:
    """The per-point layers before the last one: ``[..., C] -> [..., D]`` (the last layer's input), the
    first one through :func:`~warp_afford.models.first_layer.first_layer_relu` where asked."""
    mlp = list(enc.point_mlp)[:-2]  # [Linear, act, Linear, act, ...] less the last pair
    if first_layer_kernel:
        from warp_afford.models.first_layer import first_layer_relu

        # the autocast dtype of _encode, read from the encoder (no autocast query inside a compiled graph)
        out_dtype = torch.bfloat16 if getattr(enc, "precision", "fp32") == "bf16" and points.is_cuda else points.dtype
        points = first_layer_relu(points, mlp[0].weight, mlp[0].bias, out_dtype)
        mlp = mlp[2:]
    for layer in mlp:
        points = layer(points)
    return points


def _act_grad(act: nn.Module, z: torch.Tensor) -> torch.Tensor | None:
    """``act'(z)`` for the activations :class:`_MeanHalf` knows (ReLU as a bool mask), else ``None``."""
    if isinstance(act, nn.ReLU):
        return z > 0
    if isinstance(act, nn.LeakyReLU):
        return torch.where(z > 0, 1.0, act.negative_slope).to(z.dtype)
    if isinstance(act, nn.ELU):
        return torch.where(z > 0, 1.0, act.alpha * torch.exp(z.to(torch.promote_types(z.dtype, torch.float32)))).to(z.dtype)
    return None


class _MeanHalf(torch.autograd.Function):
    """``act(z).mean(dim=-2)`` for a pre-activation ``z = h W^T + b`` computed without a gradient (one
    GEMM shared with the max-pooled half), with the gradient of ``(h, W, b)`` written out: autograd
    through a second GEMM of ``h`` would read the ``[B, P, D]`` input once more in the forward."""

    @staticmethod
    def forward(ctx, h, w, b, out, dact):  # out = act(z).mean(-2) and dact = act'(z), computed without a gradient
        ctx.save_for_backward(h, w, dact)
        return out.clone()  # [B, k] (a fresh tensor, not an alias of an input)

    @staticmethod
    def backward(ctx, g):  # g [B, k]
        h, w, dact = ctx.saved_tensors
        gz = dact.to(h.dtype) * (g / dact.shape[-2]).unsqueeze(-2).to(h.dtype)  # [B, P, k]
        dw = gz.flatten(0, -2).t() @ h.flatten(0, -2)  # [k, D]
        return gz @ w.to(h.dtype), dw.to(w.dtype), gz.sum(dim=tuple(range(gz.dim() - 1))).to(w.dtype), None, None


def pooled_critical(enc: "PointNetEncoder | PlainPointNetEncoder", points: torch.Tensor,
                    first_layer_kernel: bool = False) -> torch.Tensor:
    """:meth:`PlainPointNetEncoder.pooled` with the max-pooled half's gradient through its critical
    points only: ``[B, P, C] -> [B, point_dims[-1]]``, the same values.

    A max-pooled channel's gradient reaches one point per cloud (its argmax), so autograd over the
    whole ``[B, P, k]`` block of the last per-point layer (``k = max_channels``) spends two thirds of
    that block's work (its two backward GEMMs and the ``[B, P, k]`` zeros-and-one gradient) on zeros.
    Here the whole last layer runs once without a gradient (one GEMM for both halves), only to find
    the argmax point of each max channel and to give the mean half its value and ``act'``. Each max
    channel is then recomputed with a gradient from its own point: that point's input row is gathered
    (``[B, k, C]``, no gradient: the points are data), the earlier per-point layers are run again on
    those ``k`` rows only (``[B, k, D]``, ``k / P`` of their work: 6 % at 128 of 2112 points), and the
    channel is one dot product. So the max-pooled half's backward touches ``[B, k, .]`` tensors only:
    nothing is scattered back into a ``[B, P, D]`` gradient. The mean half's gradient is written out
    (:class:`_MeanHalf`) for ReLU, leaky ReLU and ELU; other activations run a second GEMM for it
    under autograd.

    Same output (up to the rounding of a dot product and of the recomputed rows against a GEMM's) and
    the same weight gradients: exactly in exact arithmetic where each channel's maximum is attained at
    one point, and also where it is attained at copies of one point (repeated points of a padded
    cloud: the copies' inputs are equal, so giving the gradient to one of them or sharing it gives the
    same weight gradient). Only ties between different points differ: dense ``amax`` shares the
    gradient among them, this gives it to the first. Any activation (the maximum is taken after it,
    as in the dense path).
    """
    if enc.subtract_mean_coords:
        points = _centre_xyz(points)
    last, act = list(enc.point_mlp)[-2:]
    h = _front(enc, points, first_layer_kernel)  # [B, P, D]: the last per-point layer's input
    k = enc.max_channels
    w_max, b_max = last.weight[:k], last.bias[:k]  # [k, D], [k]
    with torch.no_grad():
        z = nn.functional.linear(h, last.weight, last.bias)  # [B, P, D_last]: both halves, one GEMM
        idx = act(z[..., :k]).argmax(dim=-2)  # [B, k]: each max channel's argmax point
        z_mean = z[..., k:]
        dact = _act_grad(act, z_mean) if z_mean.shape[-1] else None
        mean_val = act(z_mean).mean(dim=-2) if dact is not None else None
    if dact is not None:
        mean_half = _MeanHalf.apply(h, last.weight[k:], last.bias[k:], mean_val, dact)  # [B, D_last - k]
    else:
        mean_half = act(nn.functional.linear(h, last.weight[k:], last.bias[k:])).mean(dim=-2)
    x_crit = torch.gather(points, 1, idx.unsqueeze(-1).expand(-1, -1, points.shape[-1]))  # [B, k, C]
    h_crit = _front(enc, x_crit, first_layer_kernel)  # [B, k, D]: channel c's input row, recomputed with a gradient
    # bf16 under autocast: the weights rounded to it as autocast's GEMM does, the sum in float32
    dt = torch.promote_types(h_crit.dtype, torch.float32)
    w_max, b_max = w_max.to(h_crit.dtype).to(dt), b_max.to(h_crit.dtype).to(dt)
    max_half = act((h_crit.to(dt) * w_max).sum(dim=-1) + b_max)  # [B, k]
    return torch.cat([max_half.to(mean_half.dtype), mean_half], dim=-1)


class PlainPointNetEncoder(nn.Module):
    """The float32 forward of a :class:`PointNetEncoder` (same weights, shared), with no output reuse
    and no autocast: what TorchScript and ONNX export."""

    def __init__(self, enc: PointNetEncoder) -> None:
        super().__init__()
        self.point_mlp = enc.point_mlp
        self.global_mlp = enc.global_mlp
        self.subtract_mean_coords = enc.subtract_mean_coords
        self.max_channels = enc.max_channels
        self.output_dim = enc.output_dim

    def pooled(self, points: torch.Tensor) -> torch.Tensor:
        """``[B, P, C] -> [B, point_dims[-1]]``: per-point MLP, then max-pool / mean-pool halves."""
        if self.subtract_mean_coords:
            points = _centre_xyz(points)
        return _pool_halves(self.point_mlp(points), self.max_channels)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.global_mlp(self.pooled(points))
