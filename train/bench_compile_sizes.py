"""Does the compiled policy encoder reuse its graphs across nearby mini-batch sizes on a GPU?

Runs the encoder (bf16, ``compile=True``, inductor) forward + backward at a sequence of batch
sizes like those of PPO mini-batches less a few broken rows, and reports per size: the size it ran
at (padding), Dynamo's unique graphs so far, the median fwd+bwd time and the relative error of the
output against the eager bf16 encoder with the same weights.

    python train/bench_compile_sizes.py --out compile_sizes.json [--sizes 8184,8150,8190,8184,7000]

``--gemm-bound`` adds, per size, the time of the per-point layer's three dense bf16 GEMMs alone
(``[B*P, 256] x [256, 256]`` forward, and the input and weight gradients of the backward): the
floor a recomputing fused backward could approach, to set against the compiled encoder's fwd+bwd.
``--max-backward dense,critical`` times both ways of recording the max-pooled half's gradient
(:func:`warp_afford.models.pointnet.pooled_critical`), one encoder each, and reports for the critical
one the cosine and relative error of its weight gradients against the dense one's (same weights and
clouds, float32 eager): the two must agree to float32 rounding. ``--compile-mode
default,max-autotune-no-cudagraphs`` repeats every row under each ``torch.compile`` mode
(``PointNetEncoder.compile_mode``; max-autotune picks Triton GEMM templates and fuses the bias,
activation and pooling work into their epilogues where it can; its first call autotunes for minutes).
``--first-layer-kernel off,on`` repeats them without and with the first per-point layer's Triton
kernels (:mod:`warp_afford.models.first_layer`). ``--profile`` writes each row's kernel table
(``torch.profiler``, three fwd+bwd) beside ``--out``. ``--first-layer-configs`` sweeps the kernels'
launch settings (``warp_afford.models.first_layer.configure``) on the rows with the kernels on.
Runs on a bare torch install too (no rsl-rl, Warp or Newton needed).
"""
from __future__ import annotations

import argparse
import json
import time

import torch


def _bare_models_package() -> None:
    """Import ``warp_afford.models`` submodules without its ``__init__`` where rsl-rl is missing
    (the GPU image before staging): the encoder itself needs only torch."""
    import os
    import sys
    import types

    try:
        import rsl_rl  # noqa: F401
        return
    except ImportError:
        pass
    import warp_afford

    pkg = types.ModuleType("warp_afford.models")
    pkg.__path__ = [os.path.join(os.path.dirname(warp_afford.__file__), "models")]
    sys.modules["warp_afford.models"] = pkg


def gemm_bound_ms(rows: int, width: int, dev, sync, reps: int) -> float:
    """Median ms of ``Y = H @ W`` plus the backward's ``dH = dY @ W.T`` and ``dW = H.T @ dY`` in bf16
    for ``H: [rows, width]`` (the per-point 256 -> 256 layer's dense work, no activations or pooling)."""
    h = torch.randn(rows, width, device=dev, dtype=torch.bfloat16)
    w = torch.randn(width, width, device=dev, dtype=torch.bfloat16)
    dy = torch.randn(rows, width, device=dev, dtype=torch.bfloat16)
    times = []
    for i in range(reps + 2):
        sync()
        t0 = time.perf_counter()
        h @ w, dy @ w.T, h.T @ dy
        sync()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    times.sort()
    return 1e3 * times[len(times) // 2]


def grad_agreement(enc, dev, batch: int = 64, points: int = 2112) -> dict:
    """Weight gradients of the critical-point max path against the dense one: float32 eager copies of
    ``enc``, one batch of random clouds, a random linear function of the output. ``cosine`` and
    ``rel_err`` over all parameters at once, ``out_rel_err`` of the outputs."""
    from warp_afford.models.pointnet import PointNetEncoder

    x = torch.randn(batch, points, 6, device=dev, generator=torch.Generator(dev).manual_seed(1))
    w = torch.randn(enc.output_dim, device=dev, generator=torch.Generator(dev).manual_seed(2))
    outs, grads = [], []
    for mode in ("dense", "critical"):
        e = PointNetEncoder(6, precision="fp32", max_backward=mode).to(dev)
        e.load_state_dict(enc.state_dict())  # copies the tensors
        y = e(x)
        g = torch.autograd.grad((y * w).sum(), list(e.parameters()))
        outs.append(y.detach())
        grads.append(torch.cat([t.reshape(-1) for t in g]))
    cos = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    return dict(grad_check="critical vs dense, fp32 eager", batch=batch, points=points, cosine=float(cos),
                rel_err=float((grads[1] - grads[0]).norm() / grads[0].norm()),
                out_rel_err=float((outs[1] - outs[0]).norm() / outs[0].norm()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="8184,8150,8190,8184,7000")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--out", default="")
    ap.add_argument("--backend", default="inductor", help="torch.compile backend (the tests use 'eager')")
    ap.add_argument("--gemm-bound", action="store_true", help="also time the per-point layer's dense GEMMs alone")
    ap.add_argument("--device", default="cuda", help="cuda (the measurement) or cpu (a smoke run: fp32)")
    ap.add_argument("--max-backward", default="dense",
                    help="comma-separated PointNetEncoder max_backward modes to time (dense, critical)")
    ap.add_argument("--compile-mode", default="default",
                    help="comma-separated torch.compile modes to time (default, max-autotune-no-cudagraphs, ...)")
    ap.add_argument("--first-layer-kernel", default="off",
                    help="comma-separated off,on: time the encoder without and with its first-layer Triton kernels "
                         "(warp_afford.models.first_layer)")
    ap.add_argument("--first-layer-configs", default="",
                    help="semicolon-separated launch settings of the first-layer kernels to sweep on the 'on' rows, each "
                         "comma-separated KEY=VALUE of warp_afford.models.first_layer.configure (e.g. "
                         "'WGRAD_MASK=recompute;WGRAD_WARPS=8,MAX_ROW_PROGRAMS=4096'); empty: the defaults")
    ap.add_argument("--profile", action="store_true",
                    help="also write each row's CUDA kernel table (torch.profiler, 3 fwd+bwd) next to --out")
    args = ap.parse_args()
    _bare_models_package()
    from warp_afford.models.pointnet import MAX_BACKWARDS, PointNetEncoder

    modes = [m for m in args.max_backward.split(",") if m]
    if not modes or any(m not in MAX_BACKWARDS for m in modes):
        raise SystemExit(f"--max-backward {args.max_backward!r}: give modes from {MAX_BACKWARDS}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_compile_sizes needs a CUDA GPU (torch.cuda.is_available() is False); "
                         "--device cpu runs a float32 smoke test")
    from torch._dynamo.utils import counters

    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    ref = PointNetEncoder(6, precision="bf16", compile=False).to(dev)
    cmodes = [c for c in args.compile_mode.split(",") if c]
    known = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
    if not cmodes or any(c not in known for c in cmodes):
        raise SystemExit(f"--compile-mode {args.compile_mode!r}: give modes from {known}")
    fls = [f for f in args.first_layer_kernel.split(",") if f]
    if not fls or any(f not in ("off", "on") for f in fls):
        raise SystemExit(f"--first-layer-kernel {args.first_layer_kernel!r}: give off, on or off,on")
    from warp_afford.models import first_layer as first_layer_mod

    fl_configs = [{}]
    for spec in [c for c in args.first_layer_configs.split(";") if c.strip()]:
        try:
            cfg = {k.strip(): (v.strip() if k.strip() in ("WGRAD_MASK", "WGRAD_SUM") else int(v))
                   for k, v in (kv.split("=", 1) for kv in spec.split(",") if kv.strip())}
            first_layer_mod.configure(**first_layer_mod.configure(**cfg))  # checked, then put back
        except ValueError as exc:
            raise SystemExit(f"--first-layer-configs {spec!r}: {exc} (give KEY=VALUE,... per setting)")
        fl_configs.append(cfg)
    if len(fl_configs) > 1:
        fl_configs = fl_configs[1:]
    encs = {}
    for cmode in cmodes:
        for fl in fls:
            for mode in modes:
                enc = PointNetEncoder(6, precision="bf16", compile=True, max_backward=mode,
                                      first_layer_kernel=fl == "on").to(dev)
                enc.load_state_dict(ref.state_dict())
                enc.compile_backend = args.backend
                enc.compile_mode = None if cmode == "default" else cmode
                encs[cmode, fl, mode] = enc
    grad_check = grad_agreement(ref, dev) if "critical" in modes else None
    if grad_check is not None:
        print(json.dumps(grad_check), flush=True)
    rows = []
    defaults = first_layer_mod.config()
    grid = [(c, f, k, m, int(s)) for c in cmodes for f in fls
            for k in (range(len(fl_configs)) if f == "on" else [0]) for m in modes for s in args.sizes.split(",")]
    # Every encoder compiles the same function (PointNetEncoder._pooled_eager), and Dynamo keeps at most
    # recompile_limit (8) graphs per function, then runs it eagerly with only a logged warning: session 48's
    # 16-row sweep timed its last 8 rows uncompiled. Room for every row, and a hit fails loudly.
    dyn = torch._dynamo.config
    dyn.recompile_limit = max(dyn.recompile_limit, len(grid) + 8)
    dyn.fail_on_recompile_limit_hit = True
    compiled_at = {key: set() for key in encs}
    for cmode, fl, ki, mode, B in grid:
        enc = encs[cmode, fl, mode]
        graphs_before = int(counters["stats"]["unique_graphs"])
        new_size = enc.compiled_size(B) not in compiled_at[cmode, fl, mode]
        first_layer_mod.configure(**{**defaults, **(fl_configs[ki] if fl == "on" else {})})
        x = torch.randn(B, args.points, 6, device=dev, generator=torch.Generator(dev).manual_seed(B))
        t0 = time.perf_counter()
        enc(x).sum().backward()
        sync()
        first_s = time.perf_counter() - t0
        if new_size and int(counters["stats"]["unique_graphs"]) == graphs_before:
            raise SystemExit(f"bench_compile_sizes: {mode} / first-layer kernel {fl} / {cmode} at batch {B} ran "
                             "without compiling a graph (Dynamo fell back to eager); its timing would be eager's")
        compiled_at[cmode, fl, mode].add(enc.compiled_size(B))
        times = []
        for _ in range(args.reps):
            sync()
            t0 = time.perf_counter()
            enc(x).sum().backward()
            sync()
            times.append(time.perf_counter() - t0)
        y = enc(x).detach()  # recorded as in the update (the critical path runs only where a gradient is)
        with torch.no_grad():
            y_ref = ref(x)
        rel = float((y - y_ref).norm() / y_ref.norm())
        times.sort()
        row = dict(max_backward=mode, compile_mode=cmode, first_layer_kernel=fl,
                   first_layer_config=first_layer_mod.config() if fl == "on" else None, batch=B, ran_at=enc.compiled_size(B), unique_graphs=int(counters["stats"]["unique_graphs"]),
                   first_call_s=round(first_s, 3), fwd_bwd_ms=round(1e3 * times[len(times) // 2], 3),
                   rel_err_vs_eager=rel, card=torch.cuda.get_device_name() if dev.type == "cuda" else "cpu")
        if args.gemm_bound:
            row["gemm_bound_ms"] = round(gemm_bound_ms(B * args.points, 256, dev, sync, args.reps), 3)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.profile and args.out:
            from torch.profiler import ProfilerActivity, profile

            acts = [ProfilerActivity.CUDA] if dev.type == "cuda" else [ProfilerActivity.CPU]
            with profile(activities=acts) as prof:
                for _ in range(3):
                    enc(x).sum().backward()
                sync()
            key = "cuda_time_total" if dev.type == "cuda" else "cpu_time_total"
            stem = args.out[:-5] if args.out.endswith(".json") else args.out
            tag = f"{fl}{ki}" if len(fl_configs) > 1 and fl == "on" else fl
            with open(f"{stem}.prof_{cmode}_{tag}_{mode}_{B}.txt", "w") as f:
                f.write(prof.key_averages().table(sort_by=key, row_limit=30, max_name_column_width=90))
        if args.out:  # after every row: a run cut off by a timeout keeps the rows it finished
            with open(args.out, "w") as f:
                json.dump(rows if grad_check is None else {"grad_check": grad_check, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
