"""Benchmark + check of the fused policy-PointNet kernels (``warp_afford.models.fused_pointnet``).

    python train/bench_fused.py --batch 4092 --points 2112 --out bench_fused.json

For each kernel configuration (points per tile, channels per program, warps) in one process: the
forward and the forward + backward time of the per-point MLP + pooling at the given batch, next to
the same computation by torch (bf16 autocast, eager and ``torch.compile``) in the same run, and the
error of each against a float32 torch reference on the first 64 clouds (relative max error of the
pooled output, cosine similarity and relative error of the weight gradients). ``--graph`` adds the
forward + backward replayed from a CUDA graph: the GPU time alone, without the host's launches
(the dense-GEMM backward with small chunks launches nine kernels per chunk).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

def timed_ms(fn, iters: int, cuda: bool) -> float:
    """Mean wall time of ``fn()`` in ms over ``iters`` calls, after two warm-up calls (compile, autotune)."""
    import torch

    def sync():
        if cuda:
            torch.cuda.synchronize()

    fn()
    fn()
    sync()
    t = time.perf_counter()
    for _ in range(iters):
        fn()
    sync()
    return (time.perf_counter() - t) / iters * 1e3


def graphed(fn):
    """``fn`` captured in a CUDA graph (after three warm-up calls on a side stream): the returned
    replay runs it with no host launches, so its time is the GPU's alone."""
    import torch

    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        fn()
    return graph.replay


def agreement(out, grad, ref_out, ref_grad) -> dict:
    """How closely an output / flat weight gradient match the float32 reference ones."""
    import torch

    return dict(out_rel_err=((out - ref_out).abs().max() / ref_out.abs().max()).item(),
                grad_cos=torch.nn.functional.cosine_similarity(grad, ref_grad, dim=0).item(),
                grad_rel_err=((grad - ref_grad).norm() / ref_grad.norm()).item())


def finish(rows: list, out_path: str | None, **meta) -> dict:
    """The result (card, torch version, rows) written to ``out_path`` as JSON when given."""
    import torch

    cuda = torch.cuda.is_available()
    res = dict(card=torch.cuda.get_device_name() if cuda else "cpu", torch=torch.__version__, **meta, rows=rows)
    if out_path:
        with open(out_path, "w") as f:
            json.dump(res, f, indent=1)
    return res


# (points per tile, channels per program, forward warps, backward warps). Session 6 on an H200 timed
# (64,64,4,4) (64,64,8,8) (128,64,8,8) (64,128,8,8) (32,64,4,4): smaller point tiles were faster.
# Sessions 7 and 8 dropped 2-warp backwards (register spills: 0.4-0.7 s). The backward keeps a
# [channels x 256] float32 dW2 accumulator per program (128 registers a thread at 4 warps), so
# 8-warp backwards with the 4-warp forward are in the sweep.
CONFIGS = [(64, 64, 4, 4), (32, 64, 4, 4), (16, 64, 4, 4), (32, 128, 4, 4), (32, 64, 4, 8), (64, 64, 4, 8),
           (32, 32, 4, 4)]


def parse_configs(text: str) -> list[tuple[int, int, int, int]]:
    """``"32x64x4x4,16x64x2x2"`` -> [(32, 64, 4, 4), (16, 64, 2, 2)]."""
    out = []
    for item in filter(None, text.split(",")):
        parts = item.lower().split("x")
        if len(parts) != 4 or not all(q.isdigit() for q in parts):
            raise SystemExit(f"--configs: {item!r} is not BMxBNxWFxWB (e.g. 32x64x4x4)")
        out.append(tuple(int(q) for q in parts))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4092)
    p.add_argument("--points", type=int, default=2112)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--out", default=None)
    p.add_argument("--graph", action="store_true",
                   help="also time each forward + backward replayed from a CUDA graph (no host launch cost)")
    p.add_argument("--gemm-chunks", default="1024,128,32",
                   help="clouds per chunk of the dense-GEMM backward's rows, comma separated (\"\": none)")
    p.add_argument("--configs", default=None, help="kernel configurations BMxBNxWFxWB, comma separated "
                   "(points per tile, channels per program, forward / backward warps); default: the sweep above")
    args = p.parse_args(argv)
    configs = parse_configs(args.configs) if args.configs is not None else CONFIGS
    gemm_chunks = [int(v) for v in args.gemm_chunks.split(",") if v.strip()]

    import torch

    # loaded from its file: this benchmark needs only torch and triton (no Warp / Newton install)
    import importlib.util

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "warp_afford", "models", "fused_pointnet.py")
    spec = importlib.util.spec_from_file_location("fused_pointnet", path)
    fp = importlib.util.module_from_spec(spec)
    sys.modules["fused_pointnet"] = fp  # torch.compile (dynamo) looks the module up by name
    spec.loader.exec_module(fp)
    fused_point_mlp_pool, reference_point_mlp_pool = fp.fused_point_mlp_pool, fp.reference_point_mlp_pool

    if not torch.cuda.is_available():
        raise SystemExit("bench_fused.py times Triton GPU kernels: it needs a CUDA GPU (tests/_fused_worker.py "
                         "checks the same kernels on the CPU under Triton's interpreter)")
    dev = torch.device("cuda")
    cuda = True
    B, P, C, D, K = args.batch, args.points, 9, 256, 128
    torch.manual_seed(0)
    x = torch.rand(B, P, C, device=dev)
    l1, l2 = torch.nn.Linear(C, D).to(dev), torch.nn.Linear(D, D).to(dev)
    ps = [l1.weight, l1.bias, l2.weight, l2.bias]
    g_out = torch.randn(B, D, device=dev)

    def grads(fn, xx, gg):
        for q in ps:
            q.grad = None
        out = fn(xx)
        (out * gg).sum().backward()
        return out.detach().float(), torch.cat([q.grad.flatten() for q in ps])

    xs, gs = x[:64], g_out[:64]
    ref_out, ref_grad = grads(lambda xx: reference_point_mlp_pool(xx, *ps, K), xs, gs)

    def errors(fn):
        return agreement(*grads(fn, xs, gs), ref_out, ref_grad)

    def torch_bf16(xx):
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
            return reference_point_mlp_pool(xx, *ps, K).float()

    compiled = torch.compile(torch_bf16, dynamic=False) if cuda else torch_bf16
    # the compiled baseline second: it is the one to beat, and a run cut short still has it
    candidates = [("torch_bf16", torch_bf16), ("torch_bf16_compile", compiled)]
    # the fused forward with the dense-GEMM backward (cuBLAS, chunks of 1024 clouds) right after the
    # baselines: the candidate for the PPO update (session 7: the fused backward kernel is the slow half)
    # (chunks of --gemm-chunks clouds: small ones keep a chunk's activations in L2, at more launches)
    # (and, with --graph, the same backward captured in its own CUDA graph inside autograd: "gemm_graph")
    twins = {}  # a captured backward's name -> its eager twin (the replay is checked against it)
    for ch in gemm_chunks:
        for mode in ("gemm", "gemm_graph") if (args.graph and cuda) else ("gemm",):
            name = f"fused_bm32_bn64_w44_{mode}_bwd_c{ch}"
            candidates.append((name, lambda xx, ch=ch, mode=mode: fused_point_mlp_pool(
                xx, *ps, K, block_m=32, block_n=64, backward=mode, gemm_chunk=ch)))
            if mode == "gemm_graph":
                twins[name] = candidates[-2][1]
    for bm, bn, wf, wb in configs:
        candidates.append((f"fused_bm{bm}_bn{bn}_w{wf}{wb}",
                           lambda xx, c=(bm, bn, wf, wb): fused_point_mlp_pool(
                               xx, *ps, K, block_m=c[0], block_n=c[1], num_warps=(c[2], c[3]))))
    flops = 2 * B * P * (C * D + D * D)
    rows = []
    for name, fn in candidates:
        try:
            err = errors(fn)

            def infer(fn=fn):
                with torch.no_grad():
                    fn(x)

            def train(fn=fn):
                for q in ps:
                    q.grad = None
                (fn(x) * g_out).sum().backward()

            row = dict(name=name, **err, fwd_ms=timed_ms(infer, args.iters, cuda),
                       fwd_bwd_ms=timed_ms(train, args.iters, cuda))
            row["fwd_tflops"] = flops / row["fwd_ms"] / 1e9
            if name in twins:  # the replayed backward (full batch, after the timing) against the eager one
                got, want = grads(fn, x, g_out)[1], grads(twins[name], x, g_out)[1]
                row["replay_vs_eager_rel"] = ((got - want).norm() / want.norm()).item()
            if cuda and args.graph and name not in twins:  # replayed from a CUDA graph: GPU time only
                # (not around a backward that replays its own graph)
                try:
                    row["fwd_bwd_graph_ms"] = timed_ms(graphed(train), args.iters, cuda)
                except Exception as exc:
                    row["graph_error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
        except Exception as exc:  # a configuration that does not fit the card (registers, shared memory)
            row = dict(name=name, error=f"{type(exc).__name__}: {str(exc)[:300]}")
        rows.append(row)
        print(json.dumps(row), flush=True)
        finish(rows, args.out, batch=B, points=P)  # after every row: a run cut short keeps what it timed
    return finish(rows, args.out, batch=B, points=P)


if __name__ == "__main__":
    main()
