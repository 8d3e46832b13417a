"""Session 43 (CPU): does a trained ours policy use what its trained CP shows it? Session 41's and 40's
open_door ours checkpoints evaluated with `train/eval.py --ablate map|mpo|both` (the run's untrained CP in
place of the trained one for the affordance channel, the MPO, or both; map_shuffled, the control: the
trained scores moved to random points of the same object) against the same checkpoint unablated. Every condition of one checkpoint runs the same envs and reset draws (the eval env is seeded
by the run's seed), so objects pair across conditions: p is a two-sided sign-flip test over the train
objects of the paired per-object success differences (100k random flips). Run from the repository root:
python docs/results/raw/session43/ablate/compare.py > docs/results/raw/session43/ablate/compare.txt"""
import csv
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import paired_sign_flip_p  # noqa: E402

D = os.path.dirname(os.path.abspath(__file__))
RUNS = (("session 41, handle_weight=0, ours s1 (gate open)", "r2e2_s1"),
        ("session 41, handle_weight=0, ours s3 (gate open)", "r2e2_s3"),
        ("session 40, with the handle term, 16 min, ours s0", "od16_r2e2_s0"),
        ("session 40, with the handle term, 16 min, ours s3", "od16_r2e2_s3"))
CONDITIONS = ("none", "map", "mpo", "both", "map_shuffled")


def per_object(folder):
    """``{object: success rate}`` and the maps column of one evaluation."""
    rows = list(csv.DictReader(open(f"{D}/{folder}/per_object.csv")))
    return {r["object"]: float(r["rate"]) for r in rows}, rows[0]["maps"], int(rows[0]["episodes"])


print("train ASR (%) per condition; change against the unablated checkpoint, paired over the objects")
for name, prefix in RUNS:
    if not os.path.exists(f"{D}/{prefix}_none/per_object.csv"):
        continue
    base, maps, eps = per_object(f"{prefix}_none")
    print(f"== {name}: {len(base)} train objects x {eps} episodes, unablated ({maps}) {100 * np.mean(list(base.values())):.1f}")
    for c in CONDITIONS[1:]:
        if not os.path.exists(f"{D}/{prefix}_{c}/per_object.csv"):
            continue
        x, maps, _ = per_object(f"{prefix}_{c}")
        d = np.array([x[o] - base[o] for o in base])
        print(f"--ablate {c:12s} ({maps}): {100 * np.mean(list(x.values())):5.1f}  change {100 * d.mean():+6.1f}  "
              f"objects worse / better / same {int((d < 0).sum())} / {int((d > 0).sum())} / {int((d == 0).sum())}  "
              f"p {paired_sign_flip_p(d):.4f}")
