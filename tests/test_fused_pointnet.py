"""The fused policy-PointNet kernels (Triton) against their torch twin, under Triton's CPU interpreter."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("triton", reason="triton is in the dev extra; CUDA builds of torch ship it")


def test_fused_kernels_match_torch_reference_under_interpreter():
    env = dict(os.environ, TRITON_INTERPRET="1")
    worker = Path(__file__).with_name("_fused_worker.py")
    res = subprocess.run([sys.executable, str(worker)], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "ALL OK" in res.stdout, res.stdout + res.stderr


def test_fused_unavailable_on_cpu_without_interpreter_warns_and_matches_eager(monkeypatch):
    from warp_afford.models.fused_pointnet import fused_available, fused_point_mlp_pool
    from warp_afford.models.pointnet import PointNetEncoder

    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    ok, why = fused_available("cpu")
    assert not ok and "cpu" in why
    w = [torch.zeros(8, 9), torch.zeros(8), torch.zeros(16, 8), torch.zeros(16)]
    with pytest.raises(RuntimeError, match="CUDA"):
        fused_point_mlp_pool(torch.zeros(1, 4, 9), *w, 8)
    torch.manual_seed(0)
    enc = PointNetEncoder(6, point_dims=(32, 32), max_channels=16, global_dims=(16,), output_dim=8, fused=True)
    pts = torch.randn(2, 20, 6)
    with pytest.warns(UserWarning, match="fused PointNet kernels not used"):
        a = enc(pts)
    enc.fused = False
    assert torch.equal(a, enc(pts))


def test_fused_encoder_with_an_unsupported_layout_warns_and_falls_back():
    from warp_afford.models.fused_pointnet import fused_block_n
    from warp_afford.models.pointnet import PointNetEncoder

    assert fused_block_n(256, 256, 128) == 64 and fused_block_n(64, 64, 16) == 16 and fused_block_n(64, 64, 32) == 32
    assert fused_block_n(256, 256, 128, widest=128) == 128 and fused_block_n(256, 256, 64, widest=128) == 64
    with pytest.raises(ValueError, match="max_channels=8"):
        fused_block_n(64, 64, 8)
    with pytest.raises(ValueError, match="D1=48"):
        fused_block_n(48, 64, 32)
    torch.manual_seed(0)
    enc = PointNetEncoder(6, point_dims=(64, 64), max_channels=8, global_dims=(16,), output_dim=8, fused=True)
    pts = torch.randn(2, 20, 6)
    with pytest.warns(UserWarning, match="max_channels=8"):
        a = enc(pts)
    enc.fused = False
    assert torch.equal(a, enc(pts))


@pytest.mark.parametrize("bsz, p, d1, d2, k, chunk", [(5, 70, 32, 64, 32, 2), (3, 1, 32, 32, 16, 1), (2, 40, 32, 32, 0, 4),
                                                      (2, 40, 32, 32, 32, 1), (0, 10, 32, 32, 16, 4)])
def test_gemm_backward_equals_autograd_of_the_reference(bsz, p, d1, d2, k, chunk):
    """The "gemm" backward (plain torch: dense GEMMs per chunk of clouds, argmax for the max half)
    against autograd through the float32 reference, incl. dead max channels, one point per cloud,
    all-mean / all-max layouts and an empty batch."""
    from warp_afford.models.fused_pointnet import gemm_backward, reference_point_mlp_pool

    g = torch.Generator().manual_seed(bsz * 100 + p)
    x = torch.randn(bsz, p, 9, generator=g)
    ps = [torch.randn(d1, 9, generator=g) * 0.5, torch.randn(d1, generator=g) * 0.1,
          torch.randn(d2, d1, generator=g) * 0.3, torch.randn(d2, generator=g) * 0.1]
    if k:
        ps[3][0] = -1e4  # a max channel that is <= 0 everywhere: pooled 0, no gradient
    ps = [t.requires_grad_() for t in ps]
    out = reference_point_mlp_pool(x, *ps, k)
    g_out = torch.randn(out.shape, generator=g)
    (out * g_out).sum().backward()
    h2 = torch.relu(torch.relu(x @ ps[0].t() + ps[1]) @ ps[2].t() + ps[3])
    idx = h2.argmax(1).int() if bsz else torch.zeros(0, d2, dtype=torch.int32)
    got = gemm_backward(x, *[t.detach() for t in ps], out.detach(), idx, g_out, k, torch.float32, chunk_clouds=chunk)
    for a, t in zip(got, ps):
        want = t.grad if t.grad is not None else torch.zeros_like(t)
        torch.testing.assert_close(a, want, rtol=1e-5, atol=1e-6)


def test_graphed_gemm_backward_keeps_at_most_max_graphs_layouts_lru():
    """The "gemm_graph" cache of captured layouts is bounded: the least recently used layout goes
    first, and a lookup counts as a use. (The capture itself needs CUDA; this is its bookkeeping.)"""
    from warp_afford.models.fused_pointnet import _GraphedGemmBackward

    cache = _GraphedGemmBackward(max_graphs=2)
    cache._put("a", 1)
    cache._put("b", 2)
    assert cache._get("a") == 1  # "a" is now the most recent
    cache._put("c", 3)  # evicts "b"
    assert cache._get("b") is None and list(cache._graphs) == ["a", "c"]
    cache._put("d", 4)
    assert list(cache._graphs) == ["c", "d"]
    with pytest.raises(ValueError, match="max_graphs must be >= 1, got 0"):
        _GraphedGemmBackward(max_graphs=0)
