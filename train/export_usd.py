"""Export a scene and a rollout of the env to a time-sampled USD file (Newton's ViewerUSD).

    python train/export_usd.py --task pull_drawer --num-envs 4 --worlds 0 1 --steps 60 \\
        --policy scripted --out runs/scene.usda
    python train/export_usd.py --task close_door --num-envs 2 --steps 30 --policy random \\
        --points --out runs/door.usdc --device cpu

The chosen worlds (default: all) are laid out on a grid ``--spacing`` metres apart (they share
one frame in the simulation). ``--points`` adds each exported world's point cloud, coloured by
affordance. The Franka's visual meshes make files large (~40 MB .usda, ~11 MB .usdc for one
frame); prefer ``.usdc`` for long rollouts. Open the result with ``usdview <path>``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="pull_drawer", help="close_door | open_door | push_drawer | pull_drawer")
    p.add_argument("--num-envs", type=int, default=4, help="worlds (a multiple of the object count)")
    p.add_argument("--worlds", type=int, nargs="*", default=None, help="world indices to export (default: all)")
    p.add_argument("--steps", type=int, default=60, help="env steps to record after the reset frame")
    p.add_argument("--policy", default="scripted", choices=["scripted", "random", "zero"])
    p.add_argument("--out", default="runs/scene.usda", help="output .usda / .usd / .usdc")
    p.add_argument("--device", default=None, help="cpu | cuda[:N] (default: the GPU when present)")
    p.add_argument("--objects", nargs="*", default=None,
                   help="USD files / PartNet-Mobility folders / a directory (default: the shipped train split)")
    p.add_argument("--split", default="train", help="shipped split when --objects is not given")
    p.add_argument("--num-objects", type=int, default=None,
                   help="use the first N objects of the set (default: min(set size, --num-envs))")
    p.add_argument("--spacing", type=float, default=2.5, help="grid spacing between exported worlds [m]")
    p.add_argument("--points", action="store_true", help="add the point clouds (coloured by affordance)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verbose", action="store_true", help="keep Warp's module-load messages")
    return p.parse_args(argv)


def main(argv=None) -> Path:
    args = parse_args(argv)
    import warp as wp

    wp.config.quiet = not args.verbose
    from warp_afford import make_env, resolve_device
    from warp_afford.assets import load_objects, shipped_split
    from warp_afford.tasks import get_task
    from warp_afford.usd_export import record_rollout

    device = resolve_device(args.device)
    overrides = {}
    if device == "cpu":  # small clouds keep CPU runs quick
        overrides.update(cloud__num_points=512, cloud__num_surface=2048)
    t0 = time.time()
    category = get_task(args.task).category
    objects = load_objects(args.objects, category=category) if args.objects else shipped_split(category, args.split)
    k = args.num_objects if args.num_objects is not None else min(len(objects), args.num_envs)
    if not 1 <= k <= len(objects):
        raise SystemExit(f"--num-objects {k} is out of range: the object set has {len(objects)} objects")
    objects = objects[:k]
    env = make_env(args.task, args.num_envs, device=device, seed=args.seed, objects=objects, **overrides)
    t1 = time.time()
    path = record_rollout(env, args.out, args.policy, args.steps, worlds=args.worlds or None, spacing=args.spacing,
                          points=args.points)
    t2 = time.time()
    worlds = sorted(set(args.worlds)) if args.worlds else list(range(env.num_envs))
    names = [env.scene.objects[int(env.scene.world_object[w])].name for w in worlds]
    print(f"env: {args.task}, {env.num_envs} worlds on {device} (built in {t1 - t0:.1f} s)")
    print(f"recorded {args.steps} steps of policy {args.policy!r} for worlds {worlds} "
          f"({', '.join(names)}) in {t2 - t1:.1f} s")
    print(f"wrote {path}")
    print(f"open it with: usdview {path}")
    return path


if __name__ == "__main__":
    from warp_afford.cli import run_cli

    run_cli(main)
