"""Export a trained policy (deterministic mean action) to TorchScript or ONNX.

    python train/export_policy.py --checkpoint runs/pull_drawer_ours_s0/latest.pt --format jit --out policy.pt

The exported module takes ``(obs_1d, [points])`` (TorchScript) or ``obs, points`` (ONNX), as
``PointNetModel.export_inputs(obs)`` splits an env observation.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--format", default="jit", choices=["jit", "onnx"])
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import torch

    from warp_afford.models.actor_critic import export_policy

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import run

    from warp_afford.runner import AffordRunner

    if not os.path.isfile(args.checkpoint):
        raise SystemExit(f"checkpoint not found: {args.checkpoint}")
    ck = torch.load(args.checkpoint, weights_only=False, map_location="cpu")
    info = ck.get("run_info") or {}
    rargs = run.build_parser().parse_args([
        "--device", "cpu", "--task", info["task"], "--variant", info["variant"],
        "--num-points", str(info.get("num_points", 2048)), "--num-objects", "1", "--replicas", "1",
    ] + (["--small-cp"] if info.get("cp_small") else []))
    env, loop, _, _ = run.build(rargs)
    runner = AffordRunner(env, ck["train_cfg"], loop=loop, log_dir=None, device="cpu", progress=False)
    runner.alg.load(ck, {"actor": True}, strict=True)
    out = args.out or os.path.splitext(args.checkpoint)[0] + (".jit.pt" if args.format == "jit" else ".onnx")
    export_policy(runner.alg.get_policy(), out, env.get_observations(), format=args.format)
    print(f"exported {args.format} policy to {out}")


if __name__ == "__main__":
    main()
