"""Prepared in session 44, generalised in session 48 (which ran it): comparison tables (compare.txt) of a
--log-std-lr round (open_door with the hand-to-handle term, --value-norm --log-std-lr 3e-4, seeds 0-4 x ours / rl)
against session 40's round of the same seeds without the flag (10 minutes on one H100, same flags otherwise, envs and
process count). A round of other minutes or on another card does not compare by minutes, so every line is paired by
seed and the curves are also compared at equal iterations (the new run's last). Run from the repository root:
python docs/results/raw/prepared/ls_compare.py DIR CURVES > DIR/compare.txt  (DIR: the new round's raw folder;
CURVES: its curves file there, e.g. curves_open_door_7min.csv.gz for session 48's 7-minute round on an H200)"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs/results/raw
from seed_tables import curve, fmt, paired_sign_flip_p, per_seed  # noqa: E402

D40, C40 = "docs/results/raw/session40/learning_od", "curves_open_door_10min.csv.gz"
DNEW, CNEW = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else "curves_open_door_10min.csv.gz")
T, SEEDS = "open_door", range(5)


def col(d, c, m, s, tag):
    return curve(f"{d}/{c}", f"{T}_{m}_s{s}:{tag}")


def last_it(m, s):
    return max(col(DNEW, CNEW, m, s, "Policy/mean_std"))


def at(d, c, m, tag, its):
    """The tag at each seed's iteration ``its[s]`` (or the run's last one before it)."""
    out = []
    for s, i in zip(SEEDS, its):
        x = col(d, c, m, s, tag)
        out.append(x[max(k for k in x if k <= i)])
    return out


def window(d, c, m, tag, lo, hi):
    out = []
    for s in SEEDS:
        x = col(d, c, m, s, tag)
        out.append(100 * np.mean([v for k, v in x.items() if lo <= k < hi]))
    return out


def line(name, new, old, f=fmt):
    d = np.subtract(new, old)
    return f"{name:26s} log-std-lr {f(new)}  session 40 {f(old)}  change {d.mean():+6.3f}  p {paired_sign_flip_p(d):.3f}"


def fmt3(X):
    return f"{np.mean(X):.3f} {[round(float(v), 3) for v in X]}"


print(f"== --log-std-lr 3e-4 ({DNEW}/{CNEW}) against session 40 (10 min, H100): open_door with the handle term, seeds 0-4, "
      "mean ± std [per seed]; p: exact paired sign flip over seeds")
for m in ("ours", "rl"):
    its = [last_it(m, s) for s in SEEDS]
    print(f"-- {m}: iterations reached, log-std-lr {its}, session 40 {[max(col(D40, C40, m, s, 'Policy/mean_std')) for s in SEEDS]}")
    print(line("policy std at the end", at(DNEW, CNEW, m, "Policy/mean_std", its),
               [col(D40, C40, m, s, "Policy/mean_std")[max(col(D40, C40, m, s, "Policy/mean_std"))] for s in SEEDS], fmt3))
    print(line("policy std, equal iteration", at(DNEW, CNEW, m, "Policy/mean_std", its),
               at(D40, C40, m, "Policy/mean_std", its), fmt3))
    new_mean, old_mean = per_seed(DNEW, task=T, seeds=SEEDS), per_seed(D40, task=T, seeds=SEEDS)
    new_smp, old_smp = per_seed(DNEW, "_sample", task=T, seeds=SEEDS), per_seed(D40, "_sample", task=T, seeds=SEEDS)
    for k in ("train_asr", "test_asr"):
        print(line(f"{k}, mean action", new_mean[(m, k)], old_mean[(m, k)]))
        print(line(f"{k}, sampled", new_smp[(m, k)], old_smp[(m, k)]))
    gap_new = np.subtract(new_smp[(m, "train_asr")], new_mean[(m, "train_asr")])
    gap_old = np.subtract(old_smp[(m, "train_asr")], old_mean[(m, "train_asr")])
    print(line("sampled - mean, train", gap_new, gap_old))
    hi = min(its)
    for lo, up in ((0, 50), (50, 100), (100, 200), (200, hi), (hi - 50, hi)):
        tag = "Episode/success_rate"
        print(line(f"train success {lo:3d}-{up:3d} (%)", window(DNEW, CNEW, m, tag, lo, up), window(D40, C40, m, tag, lo, up)))
new, old = per_seed(DNEW, task=T, seeds=SEEDS), per_seed(D40, task=T, seeds=SEEDS)
print("== ours against rl within each round (train ASR %, mean action)")
for name, x in (("log-std-lr", new), ("session 40", old)):
    d = np.subtract(x[("ours", "train_asr")], x[("rl", "train_asr")])
    print(f"{name}: ours {fmt(x[('ours', 'train_asr')])}  rl {fmt(x[('rl', 'train_asr')])}  diff {d.mean():+5.1f}")
