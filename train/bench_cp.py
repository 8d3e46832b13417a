"""Benchmark: the Contact Predictor update, the cost that an ``ours`` iteration adds to PPO.

    python train/bench_cp.py --objects 44 --points 2048 --out bench_cp.json [--profile]

Session 6 (H200, pull_drawer at 352 envs) measured the CP update at 152 ms per PPO iteration once
its success gate opened: 30 % of an ``ours`` iteration. This script times what that update is
made of, in one process on one device, with the trainer and network that ``AffordanceLoop``
builds (reference sizes: PointNet++ SSG, 2 rounds for drawers over the objects in batches of 22,
batch-norm recalibration, then inference on every object's canonical cloud):

- ``update_ms``: one whole ``ContactPredictorTrainer.update`` (gate open, every object weighted);
- ``train_step_ms`` / ``forward_train_ms``: one minibatch (forward + backward + Adam) / its forward;
- ``recalibrate_bn_ms``, ``predict_ms``: the two no-grad passes over all objects;
- ``fps_ms`` / ``ball_query_ms``: the sampling and grouping of each SA level at minibatch size,
  through the same functions the network calls (the Warp kernels when available);
  ``sampling_share_of_update`` estimates their share of ``update_ms``.
The CP's cost per PPO iteration in training is ``update_ms`` + ``predict_ms`` (the refreshed map).

``--variants fp32,bf16`` times each in full, in the same process (bf16:
``ContactPredictorTrainer(precision="bf16")``, autocast on CUDA); ``update_speedup_vs_first``
compares with the first, ``predict_max_abs_diff_vs_first`` the scores after the same timed
updates (same seeds), and ``grad_rel_err_vs_fp64`` the weight gradients of one minibatch against
float64 ones of the same weights (how much a variant's numerics change the training signal).

The clouds are synthetic (points on the faces of random boxes of 0.3-0.8 m, the scale of the
shipped cabinets), so the ball queries see realistic neighbour counts. ``--profile`` adds the
20 most expensive operators of one update (torch.profiler) to the output. The CPU runs it with
small sizes for a smoke test only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


VARIANTS = ("fp32", "bf16")
"""--variants names: ContactPredictorTrainer precisions."""


def grad_error_vs_fp64(net, trainer, pts) -> float:
    """Relative L2 error of the weight gradients of one train-mode minibatch (the trainer's
    precision) against float64 gradients of a copy with the same weights and the same input."""
    import contextlib
    import copy

    import torch

    def grads(model, x, autocast):
        model.train()
        model.zero_grad(set_to_none=True)
        with autocast():
            out = model.logits(x, None)
        torch.sigmoid(out.double() if x.dtype == torch.float64 else out.float()).square().mean().backward()
        return torch.cat([p.grad.flatten().double() for p in model.parameters()])

    ref = copy.deepcopy(net).double()
    g64 = grads(ref, pts.double(), contextlib.nullcontext)
    snap = copy.deepcopy(net.state_dict())  # the BN running stats change in train mode: restore them
    g = grads(net, pts, trainer._autocast)
    net.load_state_dict(snap)
    net.zero_grad(set_to_none=True)
    return float((g - g64).norm() / g64.norm().clamp_min(1e-30))


def box_surface_clouds(num_objects: int, num_points: int, seed: int = 0):
    """``[K, N, 3]`` float32: points uniform on the faces of K random boxes (sides 0.3-0.8 m)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = np.empty((num_objects, num_points, 3), dtype=np.float32)
    for k in range(num_objects):
        half = rng.uniform(0.15, 0.4, size=3)
        areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
        axis = rng.choice(3, size=num_points, p=areas / areas.sum())
        p = rng.uniform(-1.0, 1.0, size=(num_points, 3))
        p[np.arange(num_points), axis] = rng.choice([-1.0, 1.0], size=num_points)
        out[k] = p * half
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=44)
    p.add_argument("--points", type=int, default=2048, help="points per object cloud (the policy's object cloud)")
    p.add_argument("--rounds", type=int, default=2, help="rounds per update (reference: 2 drawers, 6 doors)")
    p.add_argument("--batch", type=int, default=22, help="objects per CP minibatch (reference: 22)")
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--small", action="store_true", help="the narrow CP of the CPU tests")
    p.add_argument("--device", default=None)
    p.add_argument("--profile", action="store_true", help="add torch.profiler's top operators of one update")
    p.add_argument("--variants", default="fp32",
                   help="comma list, each timed in full: fp32, bf16 (autocast on CUDA); the first is the "
                        "reference of the speedup and score-difference columns")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import torch

    from bench_fused import finish, timed_ms
    from warp_afford.affordance import ContactPredictor, ContactPredictorTrainer

    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = dev.type == "cuda"
    if args.objects < 1 or args.points < 1 or args.batch < 1:
        raise SystemExit(f"--objects, --points and --batch must be >= 1 (got {args.objects}, {args.points}, {args.batch})")
    torch.manual_seed(0)
    points = torch.as_tensor(box_surface_clouds(args.objects, args.points), device=dev)  # [K, N, 3] object frame
    dgt = torch.rand(args.objects, args.points, device=dev)  # [K, N] in [0, 1]
    success = torch.full((args.objects,), 0.5)  # every object weighted, gate open

    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise SystemExit(f"--variants: unknown {bad or args.variants!r}; choose from {', '.join(VARIANTS)}")

    def sync():
        if cuda:
            torch.cuda.synchronize()

    def measure(variant: str, profile: bool) -> dict:
        precision = variant
        torch.manual_seed(0)
        net = (ContactPredictor.small() if args.small else ContactPredictor()).to(dev)
        trainer = ContactPredictorTrainer(net, lr=1e-3, rounds=args.rounds, objects_per_batch=args.batch, seed=0,
                                          precision=precision)
        rows = {"variant": variant, "precision": precision, "fps_backend": getattr(net.fps_fn, "backend", "custom")}
        rows["grad_rel_err_vs_fp64"] = grad_error_vs_fp64(net, trainer, points[: min(args.batch, args.objects)])
        rows["update_ms"] = timed_ms(lambda: trainer.update(points, dgt, success), args.iters, cuda)
        rows["predict_ms"] = timed_ms(lambda: trainer.predict(points), args.iters, cuda)
        rows["recalibrate_bn_ms"] = timed_ms(lambda: trainer.recalibrate_batchnorm(points), args.iters, cuda)
        # Agreement with the float32 / default-layout scores of the same weights (after the update above).
        rows["predict"] = trainer.predict(points)

        b = min(args.batch, args.objects)
        mb, mb_dgt = points[:b], dgt[:b]

        def forward():
            with trainer._autocast():
                return net.logits(trainer.augment(mb), None).float()

        def step():
            loss = torch.nn.functional.mse_loss(torch.sigmoid(forward()), mb_dgt)
            trainer.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            trainer.optimizer.step()

        net.train()
        rows["train_step_ms"] = timed_ms(step, args.iters, cuda)
        with torch.no_grad():
            rows["forward_train_ms"] = timed_ms(forward, args.iters, cuda)

        # Sampling and grouping of each SA level at minibatch size, through the network's own functions.
        fps, bq = [], []
        xyz = mb.contiguous()
        for sa in net.sa:
            n = xyz.shape[1]
            s, k = min(sa.npoint, n), min(sa.nsample, n)
            fps.append(dict(points=n, samples=s, ms=timed_ms(lambda: net.fps_fn(xyz, s), args.iters, cuda)))
            idx = net.fps_fn(xyz, s).long()
            centres = torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 3)).contiguous()
            bq.append(dict(points=n, centres=s, nsample=k, radius=sa.radius,
                           ms=timed_ms(lambda: net.ball_query_fn(sa.radius, k, xyz, centres), args.iters, cuda)))
            xyz = centres
        rows["fps_ms"], rows["ball_query_ms"] = fps, bq
        steps = args.rounds * -(-args.objects // args.batch)
        rows["update_steps"] = steps
        # Estimate: every training step and every batch-norm recalibration chunk samples and groups once
        # at minibatch size (the recalibration runs over the objects in chunks of --batch).
        passes = steps + -(-args.objects // args.batch)
        rows["sampling_share_of_update"] = (sum(r["ms"] for r in fps) + sum(r["ms"] for r in bq)) * passes / max(
            rows["update_ms"], 1e-9)

        if profile:
            from torch.profiler import ProfilerActivity, profile as torch_profile

            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
            sync()
            with torch_profile(activities=acts) as prof:
                trainer.update(points, dgt, success)
                sync()
            key = "cuda_time_total" if cuda else "cpu_time_total"
            rows["profile"] = prof.key_averages().table(sort_by=key, row_limit=20)
            print(rows["profile"])
        return rows

    all_rows = [measure(v, args.profile and i == 0) for i, v in enumerate(variants)]
    base = all_rows[0]["predict"]
    for r in all_rows:
        r["predict_max_abs_diff_vs_first"] = float((r.pop("predict") - base).abs().max())
        r["update_speedup_vs_first"] = all_rows[0]["update_ms"] / r["update_ms"]
    t = time.strftime("%Y-%m-%d %H:%M:%S")
    res = finish(all_rows, args.out, objects=args.objects, points=args.points, rounds=args.rounds, batch=args.batch,
                 small=args.small, date=t)
    print(json.dumps([{k: v for k, v in r.items() if k != "profile"} for r in all_rows], indent=1))
    return res


if __name__ == "__main__":
    main()
