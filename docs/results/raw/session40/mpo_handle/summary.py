"""Session 40 (CPU): where the Contact Predictor of each 16-minute open_door ours run puts its
max-affordance point (MPO), against the annotated handle. Made with
python train/affordance_maps.py --checkpoint /tmp/runs_od16/open_door_ours_s<S>/latest.pt --split <train|test> --device cpu --out /tmp/maps/s<S>_<split>
(the runs: .gpu_keep/runs_od16, unpacked with train/pack_runs.py load), whose concentration.csv is kept
here as ours_s<S>_<split>.csv. Run from the repository root:
python docs/results/raw/session40/mpo_handle/summary.py > docs/results/raw/session40/mpo_handle/summary.txt"""
import csv
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import per_seed  # noqa: E402

D = os.path.dirname(os.path.abspath(__file__))
asr = per_seed(os.path.join(os.path.dirname(D), "learning_od", "eval16"), task="open_door")
asr_s = per_seed(os.path.join(os.path.dirname(D), "learning_od", "eval16"), "_sample", task="open_door")
print("seed split   objects  MPO-handle m (mean, median)  centroid-handle m  MPO nearer than centroid  concentration"
      "  | 16-min train ASR mean / sampled")
for s in range(5):
    for sp in ("train", "test"):
        rows = list(csv.DictReader(open(os.path.join(D, f"ours_s{s}_{sp}.csv"))))
        m = np.array([float(r["mpo_handle_m"]) for r in rows])
        c = np.array([float(r["centroid_handle_m"]) for r in rows])
        k = np.array([float(r["concentration"]) for r in rows])
        tail = f"  | {asr[('ours', 'train_asr')][s]:5.1f} / {asr_s[('ours', 'train_asr')][s]:5.1f}" if sp == "train" else ""
        print(f"s{s}   {sp:5s}  {len(rows):7d}  {m.mean():.3f}, {np.median(m):.3f}                  {c.mean():.3f}"
              f"              {int((m < c).sum()):2d}/{len(rows)}                    {k.mean():.3f}{tail}")
