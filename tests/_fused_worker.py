"""Runs the fused PointNet kernels under Triton's CPU interpreter (started by test_fused_pointnet.py
with TRITON_INTERPRET=1 in the environment) and checks them against the plain-torch twin. Exits
non-zero with a message on the first mismatch."""

from __future__ import annotations

import os
import sys

assert os.environ.get("TRITON_INTERPRET") == "1", "run me with TRITON_INTERPRET=1"

import torch  # noqa: E402

from warp_afford.models.fused_pointnet import fused_point_mlp_pool, reference_point_mlp_pool  # noqa: E402


def params(c, d1, d2, seed, bias2_shift=None):
    g = torch.Generator().manual_seed(seed)
    w1 = torch.randn(d1, c, generator=g) * 0.5
    b1 = torch.randn(d1, generator=g) * 0.1
    w2 = torch.randn(d2, d1, generator=g) * 0.3
    b2 = torch.randn(d2, generator=g) * 0.1
    if bias2_shift is not None:  # channels that are <= 0 at every point: max 0, no gradient
        b2[bias2_shift] = -1e4
    return [t.requires_grad_() for t in (w1, b1, w2, b2)]


def grads(fn, x, ps, k, g_out, **kw):
    for p in ps:
        p.grad = None
    out = fn(x, *ps, k, **kw)
    (out * g_out).sum().backward()
    return out.detach(), [p.grad.clone() for p in ps]


def check(name, x, ps, k, tol, **kw):
    g_out = torch.randn(x.shape[0], ps[2].shape[0], generator=torch.Generator().manual_seed(7))
    out_f, gr_f = grads(fused_point_mlp_pool, x, ps, k, g_out, **kw)
    out_r, gr_r = grads(reference_point_mlp_pool, x, ps, k, g_out)
    errs = [(out_f - out_r).abs().max().item()] + [
        ((a - b).abs().max() / b.abs().max().clamp_min(1e-6)).item() for a, b in zip(gr_f, gr_r)]
    print(f"{name}: out {errs[0]:.2e}, grads W1 b1 W2 b2 (relative) " + " ".join(f"{e:.2e}" for e in errs[1:]))
    if not all(e <= tol for e in errs):
        sys.exit(f"{name}: fused kernels differ from the torch reference: {errs} > {tol}")
    return out_f, gr_f


def main() -> None:
    torch.manual_seed(0)
    # ragged tile: 70 points in tiles of 16, two max blocks and two mean blocks, 2 clouds per program
    x = torch.randn(5, 70, 9)
    check("random", x, params(9, 32, 64, 1), 32, 1e-5, block_m=16, block_n=16, clouds_per_prog=2)
    # the reference sizes (9 -> 256 -> 256, 128 max + 128 mean) with the default blocks
    check("reference sizes", torch.randn(2, 100, 9), params(9, 256, 256, 2), 128, 1e-5)
    # one point per cloud; more programs than clouds (empty trailing groups)
    check("one point", torch.randn(3, 1, 9), params(9, 32, 32, 3), 16, 1e-5, block_m=16, block_n=16,
          clouds_per_prog=2)
    # channels that are negative everywhere: their max is 0 and they pass no gradient
    out, _ = check("dead channels", torch.randn(2, 40, 9), params(9, 32, 32, 4, bias2_shift=[0, 5, 20]), 16,
                   1e-5, block_m=16, block_n=16)
    if not torch.all(out[:, [0, 5, 20]] == 0):
        sys.exit("dead channels: pooled value is not 0")
    # duplicated points tie for the max: the weight gradients do not depend on which one gets it
    xd = torch.randn(2, 20, 9)
    xd[:, 10:] = xd[:, :10]
    check("ties", xd, params(9, 32, 32, 5), 16, 1e-5, block_m=16, block_n=16)
    # float16 operands (float32 accumulation): close, not exact
    check("fp16 dots", torch.randn(2, 50, 9), params(9, 64, 64, 6), 32, 2e-2, block_m=16, block_n=16,
          dot_dtype=torch.float16)
    # the "gemm" backward (dense torch GEMMs) after the fused forward
    check("gemm backward", torch.randn(5, 70, 9), params(9, 32, 64, 11, bias2_shift=[3]), 32, 1e-5, block_m=16,
          block_n=16, backward="gemm")
    # small chunks (one cloud, two clouds with a partial last chunk), and the graphed variant's entry
    # point (eager on the CPU: the CUDA graph itself is measured and checked by train/bench_fused.py --graph)
    check("gemm backward, 1-cloud chunks", torch.randn(3, 40, 9), params(9, 32, 64, 12), 32, 1e-5, block_m=16,
          block_n=16, backward="gemm", gemm_chunk=1)
    check("gemm_graph backward", torch.randn(5, 40, 9), params(9, 32, 64, 13), 32, 1e-5, block_m=16,
          block_n=16, backward="gemm_graph", gemm_chunk=2)
    # a strided (non-contiguous) input and an empty batch
    xs = torch.randn(3, 30, 12)[..., :9]
    check("strided input", xs, params(9, 32, 32, 8), 16, 1e-5, block_m=16, block_n=16)
    ps = params(9, 32, 32, 9)
    out = fused_point_mlp_pool(torch.randn(0, 10, 9), *ps, 16, block_m=16, block_n=16)
    out.sum().backward()
    if out.shape != (0, 32) or any(p.grad is None or p.grad.abs().sum() != 0 for p in ps):
        sys.exit("empty batch: wrong output shape or non-zero gradients")

    # bad input names the bad value
    for kw, msg in ((dict(block_n=24), "block_n=24"), (dict(block_n=64), "multiples of block_n=64")):
        try:
            fused_point_mlp_pool(torch.randn(2, 10, 9), *params(9, 32, 32, 10), 16, **kw)
        except ValueError as exc:
            if msg not in str(exc):
                sys.exit(f"bad input: message {exc!r} lacks {msg!r}")
        else:
            sys.exit(f"bad input {kw} was accepted")
    try:
        fused_point_mlp_pool(torch.randn(2, 10, 9, requires_grad=True), *params(9, 32, 32, 10), 16, block_n=16)
    except ValueError as exc:
        assert "input points" in str(exc), exc
    else:
        sys.exit("points that require a gradient were accepted")

    # the encoder's fused path equals its eager path (same weights; float32 dots on the CPU)
    from warp_afford.models.pointnet import PointNetEncoder

    import warnings

    enc = PointNetEncoder(6, point_dims=(64, 64), max_channels=32, global_dims=(32,), output_dim=16, fused=True)
    pts = torch.randn(4, 60, 6)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = enc(pts)
    if not enc.fused or any("disagree" in str(w.message) for w in caught):
        sys.exit("encoder: the fused path disagreed with the eager one at its first call and was turned off")
    enc.fused = False
    b = enc(pts)
    if (a - b).abs().max() > 1e-5:
        sys.exit(f"encoder: fused and eager outputs differ by {(a - b).abs().max().item()}")
    print("encoder: fused == eager")
    # a fused path that disagrees with the eager one at its first call is turned off, loudly
    enc = PointNetEncoder(6, point_dims=(64, 64), max_channels=32, global_dims=(32,), output_dim=16, fused=True)
    enc._pooled_fused_impl = lambda p, widest=64: torch.full((p.shape[0], 64), float("nan"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = enc(pts)
    if enc.fused or not any("disagree" in str(w.message) for w in caught) or not torch.isfinite(a).all():
        sys.exit("encoder: a disagreeing fused path was not turned off with a warning")
    print("encoder: a bad fused path is caught")
    # fused_inference: the fused kernels without a gradient (acting), the eager path with one (the update)
    enc = PointNetEncoder(6, point_dims=(64, 64), max_channels=32, global_dims=(32,), output_dim=16,
                          fused_inference=True)
    calls = []
    impl = enc._pooled_fused_impl
    enc._pooled_fused_impl = lambda p, widest=64: calls.append(widest) or impl(p, widest)
    with torch.inference_mode():
        a = enc(pts)
    n_inference = len(calls)
    b = enc(pts)  # grad mode: eager
    if n_inference == 0 or len(calls) != n_inference or not b.requires_grad or (a - b).abs().max() > 1e-5:
        sys.exit(f"encoder: fused_inference used the fused path {calls} (inference {n_inference}); "
                 f"|diff| {(a - b.detach()).abs().max().item()}")
    print("encoder: fused_inference == eager, fused only without grad")
    # the reference layout acts with 128-channel blocks (forward only) and still equals eager
    enc = PointNetEncoder(6, fused_inference=True)  # [9, 256, 256], 128 max + 128 mean
    calls = []
    impl = enc._pooled_fused_impl
    enc._pooled_fused_impl = lambda p, widest=64: calls.append(widest) or impl(p, widest)
    pts = torch.randn(2, 40, 6)
    with torch.no_grad():
        a = enc(pts)
        enc.fused_inference = False
        b = enc(pts)
    if set(calls) != {128} or (a - b).abs().max() > 1e-4:
        sys.exit(f"encoder: forward-only blocks {calls}, |fused - eager| {(a - b).abs().max().item()}")
    print("encoder: forward-only 128-channel blocks == eager")
    print("ALL OK")


if __name__ == "__main__":
    main()
