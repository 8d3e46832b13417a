"""Does the compiled policy encoder reuse its graphs across nearby mini-batch sizes on a GPU?

Runs the encoder (bf16, ``compile=True``, inductor) forward + backward at a sequence of batch
sizes like those of PPO mini-batches less a few broken rows, and reports per size: the size it ran
at (padding), Dynamo's unique graphs so far, the median fwd+bwd time and the relative error of the
output against the eager bf16 encoder with the same weights.

    python train/bench_compile_sizes.py --out compile_sizes.json [--sizes 8184,8150,8190,8184,7000]
"""
from __future__ import annotations

import argparse
import json
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="8184,8150,8190,8184,7000")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--out", default="")
    ap.add_argument("--device", default="cuda", help="cuda (the measurement) or cpu (a smoke run: fp32)")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_compile_sizes needs a CUDA GPU (torch.cuda.is_available() is False); "
                         "--device cpu runs a float32 smoke test")
    from torch._dynamo.utils import counters

    from warp_afford.models.pointnet import PointNetEncoder

    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    enc = PointNetEncoder(6, precision="bf16", compile=True).to(dev)
    ref = PointNetEncoder(6, precision="bf16", compile=False).to(dev)
    ref.load_state_dict(enc.state_dict())
    rows = []
    for B in [int(s) for s in args.sizes.split(",")]:
        x = torch.randn(B, args.points, 6, device=dev)
        t0 = time.perf_counter()
        enc(x).sum().backward()
        sync()
        first_s = time.perf_counter() - t0
        times = []
        for _ in range(args.reps):
            sync()
            t0 = time.perf_counter()
            enc(x).sum().backward()
            sync()
            times.append(time.perf_counter() - t0)
        with torch.no_grad():
            y, y_ref = enc(x), ref(x)
        rel = float((y - y_ref).norm() / y_ref.norm())
        times.sort()
        row = dict(batch=B, ran_at=enc.compiled_size(B), unique_graphs=int(counters["stats"]["unique_graphs"]),
                   first_call_s=round(first_s, 3), fwd_bwd_ms=round(1e3 * times[len(times) // 2], 3),
                   rel_err_vs_eager=rel, card=torch.cuda.get_device_name() if dev.type == "cuda" else "cpu")
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
