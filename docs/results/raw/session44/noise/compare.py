"""Session 44 (CPU): how much noise does the success of ours s7 need (and of rl s7, for comparison)? Its 10-minute
checkpoint (0 % train ASR with the mean action, 34 % sampled on the GPU) evaluated with `train/eval.py --actions sample --noise-scale S` (actions
mean + S * (draw - mean); S = 0 is the mean action, S = 1 the training's noise: `../ablate/s7_sample_none`),
CPU Warp, pre-sampled clouds as trained, train split, 44 objects x 4 envs x 1 episode, the same envs, reset draws
and noise seed at every S. p: two-sided sign flip over the paired per-object differences against S = 1. Commands:
`python train/eval.py --checkpoint <runs_odh59>/open_door_ours_s7/latest.pt --device cpu --cloud-mode train
--splits train --replicas 4 --episodes 1 --actions sample --noise-scale S --out .../noise/s7_scale_S`
(rl s7: `open_door_rl_s7`, `rl7_scale_S`, S = 1 included).
Run from the repository root:
python docs/results/raw/session44/noise/compare.py > docs/results/raw/session44/noise/compare.txt"""
import csv
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import paired_sign_flip_p  # noqa: E402

D = os.path.dirname(os.path.abspath(__file__))
RUNS = (("ours s7 (gate open 274 of 329 iterations; GPU: 0 % mean, 34.2 % sampled)",
         [(s, f"{D}/s7_scale_{s}") for s in ("0", "0.25", "0.5", "0.75")] + [("1", f"{D}/../ablate/s7_sample_none")]),
        ("rl s7 (GPU: 0 % mean, 9.1 % sampled, 27 % training success at the end)",
         [(s, f"{D}/rl7_scale_{s}") for s in ("0", "0.5", "1")]))


def rates(folder):
    return {r["object"]: float(r["rate"]) for r in csv.DictReader(open(f"{folder}/per_object.csv"))}


for name, folders in RUNS:
    if not all(os.path.exists(f"{f}/per_object.csv") for _, f in folders):
        continue
    full = rates(folders[-1][1])
    print(f"== {name}")
    print("noise scale S | train ASR % | train MP % | change against S = 1, objects worse / better, p")
    for s, folder in folders:
        x = rates(folder)
        d = np.array([x[o] - full[o] for o in full])
        mp = 100 * np.mean([v >= 0.5 for v in x.values()])
        print(f"{s:>5s} | {100 * np.mean(list(x.values())):5.1f} | {mp:5.1f} | {100 * d.mean():+6.1f}  "
              f"{int((d < 0).sum())} / {int((d > 0).sum())}  p {paired_sign_flip_p(d):.4f}")
