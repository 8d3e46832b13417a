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
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--format", default="jit", choices=["jit", "onnx"])
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    from eval import build_policy_env, load_checkpoint, split_objects

    from warp_afford.models.actor_critic import export_policy
    from warp_afford.tasks import get_task

    ck, info = load_checkpoint(args.checkpoint, "cpu")
    # one env of one of the run's own objects: the observation layout the policy was trained on
    # (a multitask run's one-hot spans its object vocabulary, whatever the env holds)
    category = get_task(info["task"]).category
    try:
        objs = split_objects(info, category, "train", args.checkpoint)[:1]
    except (FileNotFoundError, ValueError) as exc:
        if info.get("object_vocab"):  # multitask: the env's object must be one the one-hot codes
            raise
        from warp_afford.assets import shipped_split

        # the observation layout does not depend on the object's geometry: any object of the category
        print(f"[export] the run's objects are not loadable here ({exc}); using a shipped {category} for the "
              "observation layout", flush=True)
        objs = shipped_split(category, "train")[:1]
    env, runner, _ = build_policy_env(ck, info, objs, 1, "cpu", "presampled")
    out = args.out or os.path.splitext(args.checkpoint)[0] + (".jit.pt" if args.format == "jit" else ".onnx")
    export_policy(runner.alg.get_policy(), out, env.get_observations(), format=args.format)
    print(f"exported {args.format} policy to {out}")


if __name__ == "__main__":
    from warp_afford.cli import run_cli

    run_cli(main)
