"""Session 39's comparison tables (compare.txt): the 10-minute round with --value-norm --bounds-loss-coef 1e-2
against session 37's 10-minute round with --value-norm alone (same seeds, card, envs and minutes), and
ours vs rl within the round. Run from the repository root:
python docs/results/raw/session39/learning_bl/compare.py > docs/results/raw/session39/learning_bl/compare.txt"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import K, per_seed  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

R = "docs/results/raw"


def line(m, k, X, Y):
    return (f"{m:4s} {k:9s} {np.mean(X):5.1f} ± {np.std(X, ddof=1):4.1f} vs {np.mean(Y):5.1f} ± {np.std(Y, ddof=1):4.1f}  "
            f"diff {np.mean(X) - np.mean(Y):+5.1f}  p {permutation_p_value(X, Y):.3f}  "
            f"seeds {[round(v, 1) for v in X]} vs {[round(v, 1) for v in Y]}")


a = per_seed(f"{R}/session39/learning_bl")
asm = per_seed(f"{R}/session39/learning_bl", "_sample")
ab = per_seed(f"{R}/session39/learning_bl", "_best")
c = per_seed(f"{R}/session37/learning")
print("== PopArt + bound 1e-2, 10 min (s39) vs PopArt, 10 min (s37), mean action")
for m in ("ours", "rl"):
    for k in K:
        print(line(m, k, a[(m, k)], c[(m, k)]))
print("== s39: mean action vs sampled actions (same checkpoints)")
for m in ("ours", "rl"):
    for k in K:
        print(line(m, k, a[(m, k)], asm[(m, k)]))
print("== s39 ours vs rl")
for name, x in (("mean", a), ("sample", asm), ("best", ab)):
    for k in K:
        X, Y = x[("ours", k)], x[("rl", k)]
        print(f"{name:6s} {k:9s} {np.mean(X):5.1f} vs {np.mean(Y):5.1f} diff {np.mean(X) - np.mean(Y):+5.1f} "
              f"p {permutation_p_value(X, Y):.3f}")
print("== seeds with train ASR < 5 % (mean action), by round")
for name, d in (("s33 raw returns, 10 min", "session33/learning"), ("s37 PopArt, 10 min", "session37/learning"),
                ("s39 PopArt + bound, 10 min", "session39/learning_bl"), ("s34 raw returns, 20 min", "session34/learning20"),
                ("s38 PopArt, 20 min", "session38/learning20")):
    x = per_seed(f"{R}/{d}")
    print(f"{name:28s} ours {sum(v < 5 for v in x[('ours', 'train_asr')])}/5  rl {sum(v < 5 for v in x[('rl', 'train_asr')])}/5")
