"""Prepared in session 42 (no GPU came), for the round that runs it: comparison tables (compare.txt): session 41's ten open_door runs without the hand-to-handle
term (--value-norm --set handle_weight=0, 5 seeds x ours / rl, 10 minutes) resumed for 6-8 more minutes on the
same card kind, envs and process count; ours vs rl at the longer budget, each run's resumed ASR against its
own 10-minute ASR (paired), and whether a gate-closed ours seed or a collapsed rl seed recovers. Run from the
repository root:
python docs/results/raw/prepared/odh17_compare.py DIR > DIR/compare.txt  (DIR: the new round's raw folder)"""
import glob
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs/results/raw
from seed_tables import curve, fmt, paired_sign_flip_p, per_seed, print_ours_vs_rl, print_perf  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

D10 = "docs/results/raw/session41/learning_odh"
D = sys.argv[1]  # the new round's folder, e.g. docs/results/raw/session43/learning_odh17
T = "open_door"
CURVES = sorted(glob.glob(f"{D}/curves_{T}_*min.csv.gz"))[-1]  # e.g. curves_open_door_17min.csv.gz
MIN = os.path.basename(CURVES).split("_")[-1][:-len("min.csv.gz")]  # the minutes of the resumed runs
GATE = 0.1  # AffordanceCfg.success_gate
evals = (("mean action", ""), ("sampled actions", "_sample"))


print(f"== ours vs rl, handle_weight=0, {MIN} min (10 + {int(MIN) - 10} resumed; ASR / MP %, 5 seeds, mean ± std [per seed]; "
      "p: two-sided permutation)")
for name, suffix in evals:
    print(f"-- {name}")
    print_ours_vs_rl(per_seed(D, suffix, task=T))
print(f"== each run at {MIN} min against itself at 10 min (train / test ASR %; p: exact paired sign flip)")
for name, suffix in evals:
    xr, x10 = per_seed(D, suffix, task=T), per_seed(D10, suffix, task=T)
    print(f"-- {name}")
    for m in ("ours", "rl"):
        for k in ("train_asr", "test_asr"):
            a, b = xr[(m, k)], x10[(m, k)]
            d = np.subtract(a, b)
            print(f"{m:4s} {k:9s} {MIN} min {fmt(a)}  10 min {fmt(b)}  change {d.mean():+6.1f}  "
                  f"p {paired_sign_flip_p(d):.3f}")


def series(run, tag="Episode/success_rate"):
    return curve(CURVES, f"{T}_{run}:{tag}")


print(f"== ours' CP gate (mean success EMA > {GATE}) over the {MIN} minutes; rl's same statistic (no CP to gate)")
asr = per_seed(D, task=T)
for m in ("ours", "rl"):
    for s in range(5):
        ms = series(f"{m}_s{s}", "Affordance/mean_success")
        open_its = [i for i, v in sorted(ms.items()) if v > GATE]
        first = open_its[0] if open_its else None
        print(f"{m:4s} s{s}: above the gate first at {first!s:>4s}, in {len(open_its):3d} of {len(ms)} iterations, "
              f"max EMA {max(ms.values()):.3f}, train ASR at {MIN} min {asr[(m, 'train_asr')][s]:5.1f}")

S = {(m, s): series(f"{m}_s{s}") for m in ("ours", "rl") for s in range(5)}
print("== training success (stochastic policy, %, mean over the window): the last 50 iterations of the 10-minute "
      "part and of the whole run")
n10 = {}
for m in ("ours", "rl"):
    for s in range(5):
        p = json.load(open(glob.glob(f"{D10}/perf10/perf_{T}_{m}_s{s}.json")[0]))
        n10[(m, s)] = p["iterations_timed"] + 1
for m in ("ours", "rl"):
    a = [100 * np.mean([v for i, v in S[(m, s)].items() if n10[(m, s)] - 50 <= i < n10[(m, s)]]) for s in range(5)]
    b = [100 * np.mean([v for i, v in S[(m, s)].items() if i > max(S[(m, s)]) - 50]) for s in range(5)]
    print(f"{m:4s} at 10 min {fmt(a)}  at {MIN} min {fmt(b)}  iterations {[max(S[(m, s)]) + 1 for s in range(5)]}")
X = [100 * np.mean([v for i, v in S[("ours", s)].items() if i > max(S[("ours", s)]) - 50]) for s in range(5)]
Y = [100 * np.mean([v for i, v in S[("rl", s)].items() if i > max(S[("rl", s)]) - 50]) for s in range(5)]
print(f"last 50 iterations, ours vs rl: p {permutation_p_value(X, Y):.2f}")

print("== where an iteration goes in the resumed part (ms per iteration, perf/*.json; ten processes under MPS)")
print_perf(sorted(glob.glob(f"{D}/perf/perf_{T}_*_s*.json")))
