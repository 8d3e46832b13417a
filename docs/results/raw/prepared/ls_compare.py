"""Prepared in session 44 for the next session's step 3: comparison tables (compare.txt) of open_door with the
hand-to-handle term, 10 minutes, --value-norm --log-std-lr 3e-4 (the std at its own fixed rate), seeds 0-4 x ours / rl,
against session 40's round of the same seeds without the flag (same flags otherwise, card kind, envs, minutes and
process count). Per variant, paired by seed: the policy std at the end, train / test ASR with the mean action and
with sampled actions, and the sampled-minus-mean gap. Run from the repository root:
python docs/results/raw/prepared/ls_compare.py DIR > DIR/compare.txt  (DIR: the new round's raw folder)"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs/results/raw
from seed_tables import curve, fmt, paired_sign_flip_p, per_seed  # noqa: E402

D40 = "docs/results/raw/session40/learning_od"
DNEW = sys.argv[1]
T, SEEDS = "open_door", range(5)


def std_end(d, m):
    """``Policy/mean_std`` at each seed's last logged iteration of the 10-minute curves."""
    out = []
    for s in SEEDS:
        c = curve(f"{d}/curves_{T}_10min.csv.gz", f"{T}_{m}_s{s}:Policy/mean_std")
        out.append(c[max(c)])
    return out


def line(name, new, old, f=fmt):
    d = np.subtract(new, old)
    return f"{name:22s} log-std-lr {f(new)}  session 40 {f(old)}  change {d.mean():+6.3f}  p {paired_sign_flip_p(d):.3f}"


def fmt3(X):
    return f"{np.mean(X):.3f} {[round(float(v), 3) for v in X]}"


print("== --log-std-lr 3e-4 against session 40 (open_door with the handle term, 10 min, seeds 0-4; "
      "mean ± std [per seed]; p: exact paired sign flip over seeds)")
for m in ("ours", "rl"):
    print(f"-- {m}")
    print(line("policy std at the end", std_end(DNEW, m), std_end(D40, m), fmt3))
    new_mean, old_mean = per_seed(DNEW, task=T, seeds=SEEDS), per_seed(D40, task=T, seeds=SEEDS)
    new_smp, old_smp = per_seed(DNEW, "_sample", task=T, seeds=SEEDS), per_seed(D40, "_sample", task=T, seeds=SEEDS)
    for k in ("train_asr", "test_asr"):
        print(line(f"{k}, mean action", new_mean[(m, k)], old_mean[(m, k)]))
        print(line(f"{k}, sampled", new_smp[(m, k)], old_smp[(m, k)]))
    gap_new = np.subtract(new_smp[(m, "train_asr")], new_mean[(m, "train_asr")])
    gap_old = np.subtract(old_smp[(m, "train_asr")], old_mean[(m, "train_asr")])
    print(line("sampled - mean, train", gap_new, gap_old))
