"""Session 38's comparison tables (compare.txt): per-seed ASR / MP of the eval folders, permutation tests.
Run from the repository root: python docs/results/raw/session38/learning20/compare.py"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import K, per_seed  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

R = "docs/results/raw"
a = per_seed(f"{R}/session38/learning20")
asm = per_seed(f"{R}/session38/learning20", "_sample")
ab = per_seed(f"{R}/session38/learning20", "_best")
b = per_seed(f"{R}/session34/learning20")
bsm = per_seed(f"{R}/session34/learning20", "_sample")
c = per_seed(f"{R}/session37/learning")
for name, x, y in (("PopArt 20 min vs raw returns 20 min (s34), mean action", a, b), ("same, sampled actions", asm, bsm),
                   ("PopArt 20 min vs PopArt 10 min (s37), mean action", a, c), ("PopArt 20 min: best snapshot vs latest", ab, a)):
    print("==", name)
    for m in ("ours", "rl"):
        for k in K:
            X, Y = x[(m, k)], y[(m, k)]
            print(f"{m:4s} {k:9s} {np.mean(X):5.1f} ± {np.std(X, ddof=1):4.1f} vs {np.mean(Y):5.1f} ± {np.std(Y, ddof=1):4.1f}  "
                  f"diff {np.mean(X) - np.mean(Y):+5.1f}  p {permutation_p_value(X, Y):.3f}  "
                  f"seeds {[round(v, 1) for v in X]} vs {[round(v, 1) for v in Y]}")
print("== ours vs rl")
for name, x in (("mean", a), ("sample", asm), ("best", ab)):
    for k in K:
        X, Y = x[("ours", k)], x[("rl", k)]
        print(f"{name:6s} {k:9s} diff {np.mean(X) - np.mean(Y):+5.1f} p {permutation_p_value(X, Y):.3f}")
