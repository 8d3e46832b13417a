"""Prepared in session 43 (no GPU came), for the round that runs it: comparison tables (compare.txt) of session 41's
order step 3: ours on open_door without the hand-to-handle term (--value-norm --set handle_weight=0), 10 minutes,
with the CP gate open from the start (--success-gate 0), seeds 0-9, against the gated ours and rl of the same
flags (session 41's seeds 0-4, plus step 1's seeds 5-9 where that round ran). Does ours learn in every seed once
its CP trains from the start? Run from the repository root:
python docs/results/raw/prepared/odg_compare.py DIR [DIR59] > DIR/compare.txt
(DIR: the gate-0 round's raw folder; DIR59: step 1's folder with seeds 5-9 of the gated round, if it ran)"""
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs/results/raw
from seed_tables import K, curve, diff_line, fmt, paired_sign_flip_p, per_seed, print_perf  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

D41 = "docs/results/raw/session41/learning_odh"
DG = sys.argv[1]  # the gate-0 round, e.g. docs/results/raw/session44/learning_odg
GATED = [(D41, range(0, 5))] + ([(sys.argv[2], range(5, 10))] if len(sys.argv) > 2 else [])
SEEDS = range(10)
T = "open_door"
GATE = 0.1  # the gated rounds' AffordanceCfg.success_gate
evals = (("mean action", ""), ("sampled actions", "_sample"), ("best snapshot (mean action)", "_best"))


def gated(suffix):
    """``{(method, metric): [per-seed percents]}`` of the gated rounds, their seeds in order."""
    parts = [per_seed(d, suffix, task=T, seeds=s) for d, s in GATED]
    return {k: sum((p[k] for p in parts), []) for k in parts[0]}


n_gated = sum(len(s) for _, s in GATED)
gated_seeds = [s for _, ss in GATED for s in ss]
print(f"== ours, gate 0 (seeds 0-9) against the gated ours and rl (seeds {gated_seeds[0]}-{gated_seeds[-1]}), "
      "handle_weight=0, 10 min (ASR / MP %, mean ± std [per seed]; p: two-sided permutation, unpaired)")
for name, suffix in evals:
    g0 = per_seed(DG, suffix, task=T, seeds=SEEDS, methods=("ours",))
    x = gated(suffix)
    print(f"-- {name}")
    for k in K:
        print(diff_line(k, "gate0", g0[("ours", k)], "gated", x[("ours", k)]))
    for k in K:
        print(diff_line(k, "gate0", g0[("ours", k)], "rl   ", x[("rl", k)]))
print("== the same seed with and without the gate (train / test ASR %, mean action; p: exact paired sign flip)")
g0 = per_seed(DG, task=T, seeds=SEEDS, methods=("ours",))
x = gated("")
for k in ("train_asr", "test_asr"):
    a, b = g0[("ours", k)][:n_gated], x[("ours", k)]
    d = np.subtract(a, b)
    print(f"{k:9s} gate0 {fmt(a)}  gated {fmt(b)}  change {d.mean():+6.1f}  p {paired_sign_flip_p(d):.3f}")
print("== seeds with train ASR < 5 % (mean action): "
      f"gate0 {sum(v < 5 for v in g0[('ours', 'train_asr')])}/10  "
      f"gated ours {sum(v < 5 for v in x[('ours', 'train_asr')])}/{n_gated}  "
      f"rl {sum(v < 5 for v in x[('rl', 'train_asr')])}/{n_gated}")


def series(d, run, tag="Episode/success_rate"):
    return curve(f"{d}/curves_{T}_10min.csv.gz", f"{T}_{run}:{tag}")


print("== per seed: the MPO's distance to the handle at the end (the centroid's is ~0.275 m), the success EMA's "
      f"iterations above the gated rounds' {GATE}, and the train ASR (mean action)")
for s, a in zip(SEEDS, g0[("ours", "train_asr")]):
    mpo = series(DG, f"ours_s{s}", "Affordance/mpo_handle_distance")
    ms = series(DG, f"ours_s{s}", "Affordance/mean_success")
    first = min((i for i, v in ms.items() if v > 0), default=None)
    print(f"gate0 s{s}: EMA first above 0 at {first!s:>4s} (the CP's first update), above {GATE} in "
          f"{sum(v > GATE for v in ms.values()):3d} of {len(ms)} iterations, MPO-to-handle {mpo[max(mpo)]:.3f} m "
          f"at iteration {max(mpo)}, train ASR {a:5.1f}")

print("== training success (stochastic policy, %, mean over the window of iterations): equal iterations, since ten "
      "ours processes load the card more than five ours and five rl")
S0 = {s: series(DG, f"ours_s{s}") for s in SEEDS}
SG = {s: series(d, f"ours_s{s}") for d, ss in GATED for s in ss}
SR = {s: series(d, f"rl_s{s}") for d, ss in GATED for s in ss}
n = min(max(v) for v in list(S0.values()) + list(SG.values())) + 1
for a, b in ((0, 50), (50, 100), (100, 200), (200, 300), (n - 50, n)):
    X = [100 * np.mean([v for i, v in S0[s].items() if a <= i < b]) for s in SEEDS]
    Y = [100 * np.mean([v for i, v in SG[s].items() if a <= i < b]) for s in gated_seeds]
    Z = [100 * np.mean([v for i, v in SR[s].items() if a <= i < b]) for s in gated_seeds]
    print(f"iterations {a:3d}-{b:3d}: gate0 {fmt(X)}  gated {fmt(Y)}  p {permutation_p_value(X, Y):.2f}  "
          f"rl {fmt(Z)}  p {permutation_p_value(X, Z):.2f}")
its = [max(S0[s]) + 1 for s in SEEDS]
print(f"iterations in 10 minutes: gate0 {its}; gated ours {[max(SG[s]) + 1 for s in gated_seeds]}; "
      f"rl {[max(SR[s]) + 1 for s in gated_seeds]}")

print("== where an iteration goes, gate 0 (ms per iteration, perf10/*.json; 352 envs x 16 steps; ten ours processes "
      "under MPS; cp_update is the part the PPO update did not hide)")
print_perf(sorted(glob.glob(f"{DG}/perf10/perf_{T}_ours_s*.json")))
print("-- the gated ours, for comparison")
for d, ss in GATED:
    print_perf([f"{d}/perf10/perf_{T}_ours_s{s}.json" for s in ss])
