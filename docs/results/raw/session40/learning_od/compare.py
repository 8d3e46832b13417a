"""Session 40's comparison tables (compare.txt): open_door, fresh, 5 seeds x ours / rl, --value-norm,
10 minutes (three evals) and resumed to 16 minutes (mean and sampled actions); ours vs rl at equal
minutes and at equal iterations; where ours' iterations go. Run from the repository root:
python docs/results/raw/session40/learning_od/compare.py > docs/results/raw/session40/learning_od/compare.txt"""
import csv
import glob
import gzip
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import fmt, per_seed, print_low_seeds, print_ours_vs_rl  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

D = "docs/results/raw/session40/learning_od"
T = "open_door"


print("== ours vs rl at equal minutes (ASR / MP %, 5 seeds, mean ± std [per seed]; p: two-sided permutation)")
for name, d, suffix in (("10 min, mean action", D, ""), ("10 min, sampled actions", D, "_sample"),
                        ("10 min, best snapshot (mean action)", D, "_best"),
                        ("16 min, mean action", f"{D}/eval16", ""), ("16 min, sampled actions", f"{D}/eval16", "_sample")):
    x = per_seed(d, suffix, task=T)
    print(f"-- {name}")
    print_ours_vs_rl(x)

print("== seeds with train ASR < 5 % (mean action)")
print_low_seeds([(name, d, T) for name, d in (("10 min", D), ("16 min", f"{D}/eval16"))])

rows = list(csv.reader(gzip.open(f"{D}/curves_{T}_16min.csv.gz", "rt")))
hdr = rows[0]


def series(run, tag="Episode/success_rate"):
    c = hdr.index(f"{T}_{run}:{tag}")
    return {int(r[0]): float(r[c]) for r in rows[1:] if r[c] != ""}


S = {(m, s): series(f"{m}_s{s}") for m in ("ours", "rl") for s in range(5)}
n_ours = min(max(v) for (m, _), v in S.items() if m == "ours") + 1
n_rl = min(max(v) for (m, _), v in S.items() if m == "rl") + 1
print(f"== equal iterations: training success (stochastic policy, %, mean over the window), iterations per run "
      f"after 16 min: ours >= {n_ours}, rl >= {n_rl}")
for a, b in ((0, 100), (100, 200), (200, 300), (n_ours - 100, n_ours), (n_rl - 100, n_rl)):
    who = "rl only" if b > n_ours else ""
    X = [] if who else [100 * np.mean([S[("ours", s)][i] for i in range(a, b) if i in S[("ours", s)]]) for s in range(5)]
    Y = [100 * np.mean([S[("rl", s)][i] for i in range(a, b) if i in S[("rl", s)]]) for s in range(5)]
    print(f"iterations {a:3d}-{b:3d}: ours {fmt(X) if not who else '  -  ':30s} rl {fmt(Y)}  "
          + (f"p {permutation_p_value(X, Y):.2f}" if not who else who))

print("== where an iteration goes (ms per iteration, first 10 minutes, perf10/*.json; 352 envs x 16 steps per iteration)")
for m in ("ours", "rl"):
    P = [json.load(open(f)) for f in sorted(glob.glob(f"{D}/perf10/perf_{T}_{m}_s*.json"))]
    keys = list(P[0]["ms_per_iteration"])
    parts = "  ".join(f"{k} {np.mean([p['ms_per_iteration'][k] for p in P]):6.0f}" for k in keys)
    tot = np.mean([sum(p["ms_per_iteration"].values()) for p in P])
    print(f"{m:4s} {parts}  sum {tot:6.0f}  env-steps/s {fmt([p['env_steps_per_s'] for p in P])}  "
          f"iterations {[p['iterations_timed'] + 1 for p in P]}")

print("== equal iterations, the paper's eval: train ASR (%, mean action) of the snapshots that the best-snapshot "
      "selection evaluated (eval_*_best/selection.csv; 16 episodes per env)")
sel = {}
for m in ("ours", "rl"):
    for s in range(5):
        for r in csv.DictReader(open(f"{D}/eval_{T}_{m}_s{s}_best/selection.csv")):
            sel[(m, s, int(r["iteration"]))] = 100 * float(r["train_asr"])
for it in (50, 200):
    X, Y = [sel[("ours", s, it)] for s in range(5)], [sel[("rl", s, it)] for s in range(5)]
    print(f"iteration {it:3d}: ours {fmt(X)}  rl {fmt(Y)}  p {permutation_p_value(X, Y):.2f}")
