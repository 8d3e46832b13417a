"""Session 41's comparison tables (compare.txt): open_door, fresh, 5 seeds x ours / rl, --value-norm
--set handle_weight=0 --overlap-cp-update, 10 minutes (three evals); ours vs rl, each against session 40's
same round with the hand-to-handle term (handle_weight=1); when ours' CP gate opened; where the
iterations went; the overlap benchmarks. Run from the repository root:
python docs/results/raw/session41/learning_odh/compare.py > docs/results/raw/session41/learning_odh/compare.txt"""
import csv
import glob
import gzip
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import fmt, per_seed, print_low_seeds, print_ours_vs_rl, print_perf  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

D = "docs/results/raw/session41/learning_odh"
D40 = "docs/results/raw/session40/learning_od"
T = "open_door"
GATE = 0.1  # AffordanceCfg.success_gate: a CP update needs the mean success EMA above it


print("== ours vs rl, handle_weight=0, 10 min (ASR / MP %, 5 seeds, mean ± std [per seed]; p: two-sided permutation)")
evals = (("mean action", ""), ("sampled actions", "_sample"), ("best snapshot (mean action)", "_best"))
for name, suffix in evals:
    x = per_seed(D, suffix, task=T)
    print(f"-- {name}")
    print_ours_vs_rl(x)

print("== each method without the hand-to-handle term (this round) vs with it (session 40, same seeds, flags "
      "and 10 minutes; train / test ASR %)")
for name, suffix in evals:
    x0, x1 = per_seed(D, suffix, task=T), per_seed(D40, suffix, task=T)
    print(f"-- {name}")
    for m in ("ours", "rl"):
        for k in ("train_asr", "test_asr"):
            X, Y = x0[(m, k)], x1[(m, k)]
            print(f"{m:4s} {k:9s} hw0 {fmt(X)}  hw1 {fmt(Y)}  diff {np.mean(X) - np.mean(Y):+6.1f}  "
                  f"p {permutation_p_value(X, Y):.3f}")

print("== seeds with train ASR < 5 % (mean action)")
print_low_seeds([(name, d, T) for name, d in (("handle_weight=0", D), ("handle_weight=1 (session 40)", D40))])

rows = list(csv.reader(gzip.open(f"{D}/curves_{T}_10min.csv.gz", "rt")))
hdr = rows[0]


def series(run, tag="Episode/success_rate"):
    c = hdr.index(f"{T}_{run}:{tag}")
    return {int(r[0]): float(r[c]) for r in rows[1:] if r[c] != ""}


print(f"== ours' CP gate (mean success EMA > {GATE}): first open iteration, iterations open (= CP updates), "
      "final train ASR (mean action)")
asr = per_seed(D, task=T)
for s in range(5):
    ms = series(f"ours_s{s}", "Affordance/mean_success")
    open_its = [i for i, v in sorted(ms.items()) if v > GATE]
    first = open_its[0] if open_its else None
    mpo = series(f"ours_s{s}", "Affordance/mpo_handle_distance")
    last = max(mpo)
    print(f"ours s{s}: gate first open at {first!s:>4s}, open in {len(open_its):3d} of {len(ms)} iterations, "
          f"MPO-to-handle {mpo[last]:.3f} m at iteration {last}, train ASR {asr[('ours', 'train_asr')][s]:5.1f}")

S = {(m, s): series(f"{m}_s{s}") for m in ("ours", "rl") for s in range(5)}
n_ours = min(max(v) for (m, _), v in S.items() if m == "ours") + 1
n_rl = min(max(v) for (m, _), v in S.items() if m == "rl") + 1
print(f"== training success (stochastic policy, %, mean over the window), iterations per run after 10 min: "
      f"ours >= {n_ours}, rl >= {n_rl}")
for a, b in ((0, 50), (50, 100), (100, 200), (200, 300), (n_ours - 50, n_ours)):
    X = [100 * np.mean([S[("ours", s)][i] for i in range(a, b) if i in S[("ours", s)]]) for s in range(5)]
    Y = [100 * np.mean([S[("rl", s)][i] for i in range(a, b) if i in S[("rl", s)]]) for s in range(5)]
    print(f"iterations {a:3d}-{b:3d}: ours {fmt(X):32s} rl {fmt(Y)}  p {permutation_p_value(X, Y):.2f}")
print("-- the last 50 iterations of each run")
for m in ("ours", "rl"):
    print(f"{m:4s} " + fmt([100 * np.mean([v for i, v in S[(m, s)].items() if i > max(S[(m, s)]) - 50]) for s in range(5)]))

print("== where an iteration goes (ms per iteration, perf10/*.json; 352 envs x 16 steps; ten processes under MPS; "
      "ours' cp_update is the part the PPO update did not hide)")
for m in ("ours", "rl"):
    print_perf(sorted(glob.glob(f"{D}/perf10/perf_{T}_{m}_s*.json")))

print("== train/bench_overlap.py, one process alone on the card (ms: PPO update alone, CP update alone, both in "
      "sequence, both overlapped; medians of the rounds)")
for f in sorted(glob.glob("docs/results/raw/session41/bench_overlap/*.json")):
    b = json.load(open(f))
    print(f"{b['task']:11s} {b['num_envs']:5d} envs  {b['card']}: ppo {b['ppo_ms']:6.1f}  cp {b['cp_ms']:5.1f}  "
          f"sequential {b['sequential_ms']:6.1f}  overlapped {b['overlapped_ms']:6.1f}  "
          f"speedup {b['overlap_speedup']:.3f}  hidden share of the CP {b['hidden_share']:.2f}")

print("== end-to-end smoke, pull_drawer, ours, 4092 envs x 16 steps, --success-gate 0, 5 timed iterations, same machine")
for name in ("sequential", "overlap"):
    p = json.load(open(f"docs/results/raw/session41/smoke4092/smoke_perf_ours_{name}.json"))
    parts = "  ".join(f"{k} {v:6.1f}" for k, v in p["ms_per_iteration"].items())
    print(f"{name:10s} {parts}  sum {sum(p['ms_per_iteration'].values()):6.1f}  env-steps/s {p['env_steps_per_s']:7.0f}")
