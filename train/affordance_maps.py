"""Affordance maps of a checkpoint's Contact Predictor: PNG per object, one USD of coloured points.

    python train/affordance_maps.py --checkpoint runs/pull_drawer_ours_s0/latest.pt --split test --out runs/maps

For every object of the split the CP predicts per-point scores on the object's canonical cloud
(object frame, closed pose). Writes ``<object>.png`` (points coloured blue -> red by score),
``maps.usda`` (one Points prim per object, objects side by side along y) and ``concentration.csv``
(per object: the share of affordance mass within 5 cm of the annotated handle; ``mpo_handle_m``, the
max-affordance point's distance to the handle box, which MPO and MPR use; ``centroid_handle_m``, the
same for the cloud's centroid, the MPO of the untrained CP's constant map).
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--num-objects", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--out", default="runs/maps")
    args = p.parse_args(argv)

    import torch

    from warp_afford import make_env, resolve_device
    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop
    from warp_afford.affordance.maps import render_png
    from warp_afford.tasks import get_task
    from warp_afford.usd_export import add_points, affordance_colors

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from eval import load_checkpoint, run_overrides, split_objects

    device = resolve_device(args.device)
    ck, info = load_checkpoint(args.checkpoint, device)
    aff = ck.get("affordance") or {}
    if "predictor" not in aff:
        raise SystemExit(f"{args.checkpoint} has no Contact Predictor (variant {info.get('variant')!r})")
    task = get_task(info["task"])
    # the run's own train objects, or the test split (as train/eval.py evaluates them)
    objs = split_objects(info, task.category, args.split, args.checkpoint)[: args.num_objects]
    if not objs:
        raise SystemExit(f"{args.checkpoint}: no {args.split} objects to map")
    env = make_env(info["task"], len(objs), device=device, objects=objs, contact_source="none",
                   cloud__num_points=int(info.get("num_points", 2048)), **run_overrides(info))  # the run's --set
    loop = AffordanceLoop(env, AffordanceCfg(variant=info["variant"], cp_small=bool(info.get("cp_small", False))))
    loop.predictor.load_state_dict(aff["predictor"])
    loop._refresh_scores()
    pts = loop.points_obj0.cpu().numpy()
    scores = loop.scores.cpu().numpy()
    conc = loop.concentration().cpu().numpy()
    mpo_d = loop.mpo_handle_distance().cpu().numpy()
    from warp_afford.affordance import mpo_handle_distance

    # the untrained CP's map is constant: its MPO is the cloud's centroid (the reference distance)
    centroid_d = mpo_handle_distance(loop.points_part0, torch.zeros_like(loop.scores), loop.handle_center_p,
                                     loop.handle_half_extents_p).cpu().numpy()
    os.makedirs(args.out, exist_ok=True)
    usd = os.path.join(args.out, "maps.usda")
    if os.path.exists(usd):
        os.remove(usd)
    with open(os.path.join(args.out, "concentration.csv"), "w") as f:
        f.write("object,concentration,mpo_handle_m,centroid_handle_m\n")
        for i, o in enumerate(objs):
            render_png(pts[i], scores[i], os.path.join(args.out, f"{o.name}.png"))
            shifted = pts[i] + [0.0, 1.2 * i, 0.0]
            add_points(usd, shifted, affordance_colors(scores[i]), prim_path=f"/maps/{o.name}")
            f.write(f"{o.name},{conc[i]:.4f},{mpo_d[i]:.4f},{centroid_d[i]:.4f}\n")
    print(f"wrote {len(objs)} maps to {args.out} (mean concentration {conc.mean():.3f}, max-affordance point "
          f"{mpo_d.mean():.3f} m from the handle against {centroid_d.mean():.3f} m for the centroid); usdview {usd}")


if __name__ == "__main__":
    from warp_afford.cli import run_cli

    run_cli(main)
