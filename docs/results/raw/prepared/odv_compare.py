"""Prepared in session 44 (for the round that runs it): comparison tables (compare.txt) of the order's step 4:
which of ours' two affordance channels carries its gain on open_door without the hand-to-handle term
(--value-norm --set handle_weight=0 --success-gate 0, 10 minutes, seeds 0-9). `no_mpr` drops the reward toward
the map's peak (the MPR), `no_mpo` drops the max-affordance point from the observation; the per-point map stays
in the observation of both. Each is compared with step 3's ours (the same flags, seeds, minutes and process
count: ten processes per round), unpaired over the seeds and paired by seed. Run from the repository root:
python docs/results/raw/prepared/odv_compare.py DIRV DIRG > DIRV/compare.txt
(DIRV: this round's raw folder; DIRG: step 3's, the gate-0 ours round)"""
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs/results/raw
from seed_tables import K, curve, diff_line, fmt, paired_sign_flip_p, per_seed, print_perf  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

DV, DG = sys.argv[1], sys.argv[2]
SEEDS = range(10)
T = "open_door"
VARIANTS = ("no_mpr", "no_mpo")
evals = (("mean action", ""), ("sampled actions", "_sample"), ("best snapshot (mean action)", "_best"))


def tables(suffix):
    """``{(method, metric): [per-seed percents]}`` of ours (step 3) and the two variants (this round)."""
    return {**per_seed(DG, suffix, task=T, seeds=SEEDS, methods=("ours",)),
            **per_seed(DV, suffix, task=T, seeds=SEEDS, methods=VARIANTS)}


def line(k, a, X, b, Y):
    return diff_line(k, f"{a:6s}", X, f"{b:6s}", Y)


print("== no_mpr and no_mpo against ours, gate 0, handle_weight=0, 10 min, seeds 0-9 (ASR / MP %, mean ± std "
      "[per seed]; p: two-sided permutation, unpaired)")
for name, suffix in evals:
    x = tables(suffix)
    print(f"-- {name}")
    for v in VARIANTS:
        for k in K:
            print(line(k, v, x[(v, k)], "ours", x[("ours", k)]))
    for k in K:
        print(line(k, VARIANTS[0], x[(VARIANTS[0], k)], VARIANTS[1], x[(VARIANTS[1], k)]))

print("== the same seed with ours and each variant (train / test ASR %, mean action; p: exact paired sign flip)")
x = tables("")
for v in VARIANTS:
    for k in ("train_asr", "test_asr"):
        d = np.subtract(x[(v, k)], x[("ours", k)])
        print(f"{v:6s} {k:9s} change against ours {d.mean():+6.1f}  seeds worse / better / same "
              f"{sum(d < 0)} / {sum(d > 0)} / {sum(d == 0)}  p {paired_sign_flip_p(d):.3f}")
print("== seeds with train ASR < 5 % (mean action): "
      + "  ".join(f"{m} {sum(v < 5 for v in x[(m, 'train_asr')])}/10" for m in ("ours",) + VARIANTS))


def series(d, run, tag="Episode/success_rate"):
    """``{iteration: value}`` of ``tag`` of run ``<variant>_s<seed>`` in ``d``'s 10-minute curves ({} if not logged)."""
    try:
        return curve(f"{d}/curves_{T}_10min.csv.gz", f"{T}_{run}:{tag}")
    except ValueError:  # a tag the run did not log
        return {}


def last_mean(values, n=50):
    """Mean of the last ``n`` logged iterations (NaN for none)."""
    return float(np.mean([values[i] for i in sorted(values)[-n:]])) if values else float("nan")


RUNS = [("ours", DG)] + [(v, DV) for v in VARIANTS]
print("== per seed, the last 50 iterations: the MPR paid per env-step (Reward/extra; no_mpr: none), the task's "
      "orientation term (Reward/orientation), their ratio, the MPO's distance to the handle (the centroid's is "
      "~0.275 m) and the train ASR (mean action)")
for m, d in RUNS:
    for s, a in zip(SEEDS, x[(m, "train_asr")]):
        mpr, ori = (last_mean(series(d, f"{m}_s{s}", f"Reward/{t}")) for t in ("extra", "orientation"))
        mpo = last_mean(series(d, f"{m}_s{s}", "Affordance/mpo_handle_distance"))
        print(f"{m:6s} s{s}: MPR {mpr:9.5f}  orientation {ori:9.5f}  MPR / orientation {mpr / ori:7.3f}  "
              f"MPO-to-handle {mpo:.3f} m  train ASR {a:5.1f}")

print("== training success (stochastic policy, %, mean over the window of iterations), at equal iterations")
S = {m: {s: series(d, f"{m}_s{s}") for s in SEEDS} for m, d in RUNS}
n = min(max(v) for m in S for v in S[m].values()) + 1
for a, b in ((0, 50), (50, 100), (100, 200), (200, 300), (n - 50, n)):
    X = {m: [100 * np.mean([v for i, v in S[m][s].items() if a <= i < b]) for s in SEEDS] for m in S}
    print(f"iterations {a:3d}-{b:3d}: ours {fmt(X['ours'])}  "
          + "  ".join(f"{v} {fmt(X[v])}  p {permutation_p_value(X[v], X['ours']):.2f}" for v in VARIANTS))
print("iterations in 10 minutes: " + "; ".join(f"{m} {[max(S[m][s]) + 1 for s in SEEDS]}" for m in S))

print("== where an iteration goes (ms per iteration, perf10/*.json; 352 envs x 16 steps; ten processes under MPS "
      "in each round; cp_update is the part the PPO update did not hide)")
for m, d in RUNS:
    print_perf(sorted(glob.glob(f"{d}/perf10/perf_{T}_{m}_s*.json")))
