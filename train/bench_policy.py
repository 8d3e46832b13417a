"""Benchmark: the policy's PointNet encoder, the cost that bounds end-to-end training.

    python train/bench_policy.py --batch 4092 --points 2112 [--modes fp32 bf16 bf16_compile] --out bench_policy.json

Per mode, in one process on one device: the forward at inference (what ``alg.act`` pays per env
step) and the forward + backward of one PPO minibatch (what the update pays 2 epochs x
num_mini_batches times per iteration), with the memory that the per-point activations take and
a lower bound from memory traffic (the [B, P, 256] activations written and read by the
per-point layers, at the card's bandwidth given by ``--bandwidth-gbs``). Modes: ``fp32`` (TF32
matmuls), ``bf16`` (autocast, the training default on CUDA), ``*_compile`` (``torch.compile`` of
the encoder), ``bf16_fused`` (the fused Triton kernels of ``warp_afford.models.fused_pointnet``).
Every mode is also checked against the float32 encoder on the first 256 clouds (same weights):
``out_rel_err`` (max abs error of the feature / its max abs) and ``grad_cos`` (cosine similarity of
the whole weight gradient of a fixed loss) say that the fast modes compute the same thing. The CPU
runs it with small sizes for a smoke test only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4092, help="clouds per call (a minibatch or all envs)")
    p.add_argument("--points", type=int, default=2112)
    p.add_argument("--channels", type=int, default=6)
    p.add_argument("--modes", nargs="+", default=["fp32", "bf16", "bf16_compile"])
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--device", default=None)
    p.add_argument("--bandwidth-gbs", type=float, default=3350.0, help="card memory bandwidth (H100 SXM: 3350)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import torch

    from bench_fused import agreement, finish, timed_ms
    from warp_afford.models import PointNetEncoder

    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = dev.type == "cuda"
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = True
    else:
        print("[bench_policy] no GPU in use: every mode runs as the fp32 eager encoder (bf16 autocast, "
              "torch.compile and the fused kernels are CUDA paths); rows say so in 'ran'", flush=True)
    B, P, C = args.batch, args.points, args.channels
    gen = torch.Generator(device=dev).manual_seed(0)
    x = torch.rand(B, P, C, device=dev, generator=gen)

    xs = x[: min(B, 256)]
    torch.manual_seed(0)
    ref_enc = PointNetEncoder(C, precision="fp32").to(dev)

    def out_and_grad(enc):
        enc.zero_grad(set_to_none=True)
        out = enc(xs)
        out.square().mean().backward()
        grad = torch.cat([p.grad.flatten() for p in enc.parameters()])
        enc.zero_grad(set_to_none=True)
        return out.detach().float(), grad

    ref_out, ref_grad = out_and_grad(ref_enc)

    rows = []
    for mode in args.modes:
        precision = "bf16" if mode.startswith("bf16") else "fp32"
        torch.manual_seed(0)
        enc = PointNetEncoder(C, precision=precision, compile=mode.endswith("_compile"),
                              fused=mode.endswith("_fused")).to(dev)  # as --compile-policy / --fused-policy
        head = torch.nn.Linear(enc.output_dim, 1).to(dev)
        fwd = enc
        opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=1e-4)

        def infer():
            with torch.inference_mode():
                fwd(x)

        def train_step():
            opt.zero_grad(set_to_none=True)
            head(fwd(x)).square().mean().backward()
            opt.step()

        # what actually ran: bf16 autocast, torch.compile and the fused kernels are CUDA paths
        ran = mode if cuda else "fp32 eager (CPU)"
        try:
            agree = agreement(*out_and_grad(enc), ref_out, ref_grad)
            if cuda:
                torch.cuda.reset_peak_memory_stats(dev)
            ms_inf = timed_ms(infer, args.iters, cuda)
            ms_train = timed_ms(train_step, args.iters, cuda)
            peak = torch.cuda.max_memory_allocated(dev) / 2**30 if cuda else None
        except Exception as exc:
            rows.append(dict(mode=mode, ran=ran, error=repr(exc)[:300]))
            continue
        if cuda and mode.endswith("_fused") and not enc.fused:
            ran = mode.replace("_fused", "") + " eager (the fused kernels turned themselves off)"
        elem = 2 if precision == "bf16" else 4
        act_bytes = B * P * 256 * elem  # one [B, P, 256] activation
        # Forward: write h1, relu, read h1 / write h2, relu, read for pooling: ~8 activation passes;
        # backward: ~17 (pooling grad, relu grads, two matmul grads). A lower bound, not a model.
        bound_inf = 8 * act_bytes / (args.bandwidth_gbs * 1e9) * 1e3
        bound_train = 25 * act_bytes / (args.bandwidth_gbs * 1e9) * 1e3
        flops = 2 * B * P * ((C + 3) * 256 + 256 * 256)
        rows.append(dict(mode=mode, ran=ran, batch=B, points=P, infer_ms=ms_inf, train_ms=ms_train,
                         infer_tflops=flops / ms_inf / 1e9, train_tflops=3 * flops / ms_train / 1e9,
                         traffic_bound_infer_ms=bound_inf, traffic_bound_train_ms=bound_train, peak_gib=peak,
                         **agree))
        print(json.dumps(rows[-1]), flush=True)
    return finish(rows, args.out, device=str(dev))


if __name__ == "__main__":
    main()
