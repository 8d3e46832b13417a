"""Session 44 (CPU): is the policy's std held near 1 by the optimiser's step size or by its gradient? For each
of this round's ten 10-minute checkpoints: the actor's per-dimension log-std parameter (it starts at 0, std 1),
against the most Adam could have moved it: each optimiser step moves a parameter by at most about its learning
rate, and an iteration takes 16 steps (2 epochs x 8 mini-batches), so the bound is 16 x the sum of the logged
rate (`Loss/learning_rate`, the adaptive rate at the end of each update). A parameter whose gradient kept one
sign would move by about the bound; one that moves by a small share of it had a gradient of small mean
against its spread. Needs the unpacked checkpoints (`train/pack_runs.py load .gpu_keep/runs_odh59 RUNS`):
python docs/results/raw/session44/learning_odh59/log_std.py RUNS > docs/results/raw/session44/learning_odh59/log_std.txt"""
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import curve  # noqa: E402

RUNS = sys.argv[1]
CURVES = "docs/results/raw/session44/learning_odh59/curves_open_door_10min.csv.gz"
print("run      | iteration | log-std per action dimension: min / mean / max | Adam's bound, 16 x sum of the rate | "
      "largest |move| / bound")
for m in ("ours", "rl"):
    for s in range(5, 10):
        ck = torch.load(f"{RUNS}/open_door_{m}_s{s}/latest.pt", map_location="cpu", weights_only=False)
        log_std = ck["actor_state_dict"]["distribution.log_std_param"].numpy()
        lr = curve(CURVES, f"open_door_{m}_s{s}:Loss/learning_rate")
        bound = 16 * sum(lr.values())
        print(f"{m}_s{s:<4d} | {ck['iter']:9d} | {log_std.min():+.3f} / {log_std.mean():+.3f} / {log_std.max():+.3f} "
              f"| {bound:.3f} | {np.abs(log_std).max() / bound:.2f}")
