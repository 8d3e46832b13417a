"""The policy PointNet's first-layer kernels (warp_afford.models.first_layer): the Triton kernels
against their torch twin under Triton's CPU interpreter, the op's torch path and autograd on the
CPU, and the encoder flag."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from warp_afford.models.first_layer import first_layer_relu
from warp_afford.models.pointnet import PointNetEncoder


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton is in the dev extra; CUDA builds of torch ship it")
def test_first_layer_kernels_match_torch_under_interpreter():
    """Forward and weight gradient: one point, no points, a partial tile, dead channels, other
    widths, several tiles per program; and the encoder (dense and critical) with the kernels."""
    env = dict(os.environ, TRITON_INTERPRET="1")
    worker = Path(__file__).with_name("_first_layer_worker.py")
    res = subprocess.run([sys.executable, str(worker)], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "ALL OK" in res.stdout, res.stdout + res.stderr


def test_first_layer_op_matches_linear_relu_in_float64():
    """The op's torch path (the CPU without the interpreter): values and weight gradients equal
    ``relu(nn.Linear)``'s, eager and under torch.compile; no points; bad input refused by name."""
    torch.manual_seed(0)
    lin = torch.nn.Linear(9, 256).double()
    for shape in ((3, 50), (1, 1), (0, 4)):
        x = torch.randn(*shape, 9, dtype=torch.float64)
        g = torch.randn(*shape, 256, dtype=torch.float64)
        h = first_layer_relu(x, lin.weight, lin.bias)
        assert h.dtype == torch.float64 and h.shape == (*shape, 256)
        got = torch.autograd.grad((h * g).sum(), [lin.weight, lin.bias], allow_unused=True)
        h0 = torch.relu(lin(x))
        want = torch.autograd.grad((h0 * g).sum(), [lin.weight, lin.bias], allow_unused=True)
        torch.testing.assert_close(h, h0, rtol=0, atol=0)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    x = torch.randn(2, 7, 9, dtype=torch.float64)
    f = torch.compile(lambda x: first_layer_relu(x, lin.weight, lin.bias), backend="eager", fullgraph=True)
    torch.testing.assert_close(f(x), torch.relu(lin(x)))
    with pytest.raises(ValueError, match=r"x \[\.\.\., 8\], W \(256, 9\), b \(256,\) do not fit"):
        first_layer_relu(torch.zeros(2, 8, dtype=torch.float64), lin.weight, lin.bias)
    with pytest.raises(ValueError, match="200 output channels; the kernels need a multiple of 128"):
        first_layer_relu(torch.zeros(2, 9), torch.zeros(200, 9), torch.zeros(200))
    with pytest.raises(ValueError, match="x must not require a gradient"):
        first_layer_relu(torch.zeros(2, 9, requires_grad=True), torch.zeros(128, 9), torch.zeros(128))


def test_encoder_first_layer_kernel_flag(monkeypatch):
    """Where the kernels cannot run (a CPU tensor, no interpreter) the encoder warns once and gives the
    plain path's output and gradients; layouts the kernels do not implement are refused by name."""
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    torch.manual_seed(0)
    ref = PointNetEncoder(6).double()
    enc = PointNetEncoder(6, first_layer_kernel=True).double()
    enc.load_state_dict(ref.state_dict())
    x = torch.randn(2, 30, 6, dtype=torch.float64)
    with pytest.warns(UserWarning, match="first-layer kernels not used: .*nn.Linear runs"):
        y = enc(x)
    torch.testing.assert_close(y, ref(x), rtol=0, atol=0)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once only
        enc(x)
    for kw, bad in ((dict(activation="elu"), "'elu'"), (dict(point_dims=(200, 256)), r"\(200, 256\)"),
                    (dict(point_dims=(256,), max_channels=128), r"\(256,\)")):
        with pytest.raises(ValueError, match=f"first_layer_kernel: .*{bad}"):
            PointNetEncoder(6, first_layer_kernel=True, **kw)


def test_first_layer_configure_refuses_bad_settings():
    """Launch settings are checked by name and value, and handed back for restoring."""
    from warp_afford.models import first_layer as fl

    for kw, msg in ((dict(BLOCK=3), "unknown settings \\['BLOCK'\\]"), (dict(BM=48), "BM=48: give a power of two"),
                    (dict(BD=8), "BD=8: the dots need tiles of at least 16"), (dict(WGRAD_WARPS=0), "integer >= 1"),
                    (dict(WGRAD_MASK="guess"), "WGRAD_MASK='guess': give one of"),
                    (dict(WGRAD_SUM="mma"), "WGRAD_SUM='mma': give one of"),
                    (dict(WGRAD_BM=8), "WGRAD_BM=8: the dots need tiles of at least 16"),
                    (dict(WGRAD_BM=4, WGRAD_SUM="fma"), "WGRAD_BM=4: the fma sums need tiles of at least 8")):
        with pytest.raises(ValueError, match=msg):
            fl.configure(**kw)
    old = fl.configure(MAX_ROW_PROGRAMS=3, WGRAD_WARPS=8)
    assert fl.config()["MAX_ROW_PROGRAMS"] == 3 and fl.config()["WGRAD_WARPS"] == 8
    fl.configure(**old)
    assert fl.config() == old and (old["WGRAD_MASK"], old["WGRAD_SUM"]) == ("recompute", "dot")
