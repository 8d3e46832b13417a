"""Runs the first-layer Triton kernels under Triton's CPU interpreter (started by
test_first_layer.py with TRITON_INTERPRET=1) against the plain-torch twin, and the encoder with
``first_layer_kernel=True`` against the plain encoder. Exits non-zero on the first mismatch."""

from __future__ import annotations

import os
import sys

assert os.environ.get("TRITON_INTERPRET") == "1", "run me with TRITON_INTERPRET=1"

import torch  # noqa: E402

from warp_afford.models import first_layer as fl  # noqa: E402
from warp_afford.models.pointnet import PointNetEncoder  # noqa: E402


def fail(msg: str) -> None:
    print("FAIL", msg)
    sys.exit(1)


def case(name: str, n: int, c: int = 9, d: int = 256, dead: bool = False, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, c, generator=g)
    w = (torch.randn(d, c, generator=g) * 0.5).requires_grad_()
    b = (torch.randn(d, generator=g) * 0.1)
    if dead:  # channels cut at every point: zero output, zero gradient
        b[:5] = -1e4
    b.requires_grad_()
    gh = torch.randn(n, d, generator=g)
    h = fl.first_layer_relu(x, w, b)
    dw, db = torch.autograd.grad((h * gh).sum(), [w, b]) if n else (torch.zeros_like(w), torch.zeros_like(b))
    h0 = torch.relu(x @ w.t() + b)
    dw0, db0 = torch.autograd.grad((h0 * gh).sum(), [w, b]) if n else (torch.zeros_like(w), torch.zeros_like(b))
    errs = [(h - h0).abs().max().item() if n else 0.0, (dw - dw0).abs().max().item() / max(1.0, dw0.abs().max().item()),
            (db - db0).abs().max().item() / max(1.0, db0.abs().max().item())]
    if h.shape != (n, d) or max(errs) > 1e-5:
        fail(f"{name}: shape {tuple(h.shape)}, errors (h, dW, db) {errs}")
    if dead and (h[:, :5].abs().max() if n else 0) != 0 or dead and n and dw[:5].abs().max() != 0:
        fail(f"{name}: dead channels leak")
    print("ok", name, errs)


def main() -> None:
    case("one point", 1)
    case("no points", 0)
    case("a partial tile", fl.BM + 3)
    case("dead channels", 2 * fl.BM, dead=True)
    case("4 input channels, 128 outputs", 50, c=4, d=128)
    case("17 input channels (padded dot of 32)", 70, c=17)
    fl.configure(MAX_ROW_PROGRAMS=2)  # each weight-gradient program walks several tiles, the last one partial
    case("several tiles per program", 5 * fl.BM + 7)
    case("several tiles per program, dead", 4 * fl.BM, dead=True)
    assert fl.WGRAD_MASK == "recompute"  # the default above: the mask from x W^T + b
    fl.configure(WGRAD_MASK="saved")  # the mask from the forward's saved activation instead
    case("mask saved", 5 * fl.BM + 7)
    case("mask saved, dead", 4 * fl.BM, dead=True)
    case("mask saved, one point", 1)
    case("mask saved, no points", 0)
    fl.configure(BM=16, WGRAD_BM=16, BD=256, MAX_ROW_PROGRAMS=3, WGRAD_MASK="saved")  # other tiles: the same math
    case("16-row tiles, 256 channels a program", 70)
    fl.configure(BM=64, WGRAD_BM=8, BD=128, MAX_ROW_PROGRAMS=3, WGRAD_SUM="fma")  # multiply-adds instead of the dot
    case("fma sums", 70)
    fl.configure(WGRAD_MASK="recompute")
    case("fma sums, dead, mask recomputed", 4 * 8 + 5, dead=True)
    case("fma sums, 17 input channels", 40, c=17)
    fl.configure(BM=64, WGRAD_BM=64, BD=128, MAX_ROW_PROGRAMS=1024, WGRAD_MASK="recompute", WGRAD_SUM="dot")
    # the encoder (at the defaults): the kernels give the plain path's output and weight gradients, dense and critical
    torch.manual_seed(0)
    x = torch.randn(3, 40, 6)
    x[1, 20:] = x[1, :20]
    wout = torch.randn(128)
    ref = PointNetEncoder(6)
    for mode in ("dense", "critical"):
        enc = PointNetEncoder(6, max_backward=mode, first_layer_kernel=True)
        enc.load_state_dict(ref.state_dict())
        outs = []
        for e in (ref, enc):
            y = e(x)
            outs.append((y, torch.autograd.grad((y * wout).sum(), list(e.parameters()))))
        (y0, g0), (y1, g1) = outs
        err = max([(y1 - y0).abs().max().item()] + [((a - b).abs().max() / b.abs().max().clamp_min(1e-6)).item()
                                                     for a, b in zip(g1, g0)])
        if err > 1e-4:
            fail(f"encoder {mode}: max error {err}")
        print("ok encoder", mode, err)
    print("ALL OK")


if __name__ == "__main__":
    main()
