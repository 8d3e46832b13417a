"""Prepared in session 42 (no GPU came), for the round that runs it: comparison tables (compare.txt): open_door, fresh, --value-norm --set handle_weight=0, 10 minutes,
5 seeds x ours / rl (seeds 5-9, the new round) pooled with session 41's seeds 0-4 (same flags, card kind, envs,
minutes and process count) into 10 vs 10; the CP gate of every ours seed against its ASR; where the iterations
went. Run from the repository root:
python docs/results/raw/prepared/odh59_compare.py DIR > DIR/compare.txt  (DIR: the new round's raw folder)"""
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # docs/results/raw
from seed_tables import K, curve, diff_line, fmt, per_seed, print_perf  # noqa: E402

from warp_afford.metrics import permutation_p_value  # noqa: E402

D41 = "docs/results/raw/session41/learning_odh"
DNEW = sys.argv[1]  # the new round's folder, e.g. docs/results/raw/session43/learning_odh59
HALVES = ((D41, range(0, 5)), (DNEW, range(5, 10)))
T = "open_door"
GATE = 0.1  # AffordanceCfg.success_gate: a CP update needs the mean success EMA above it
evals = (("mean action", ""), ("sampled actions", "_sample"), ("best snapshot (mean action)", "_best"))


def pooled(suffix):
    """``{(method, metric): [10 per-seed percents]}``, seeds 0-4 then 5-9."""
    parts = [per_seed(d, suffix, task=T, seeds=s) for d, s in HALVES]
    return {k: parts[0][k] + parts[1][k] for k in parts[0]}


print("== ours vs rl, handle_weight=0, 10 min, seeds 0-9 pooled (ASR / MP %, mean ± std [per seed]; "
      "p: two-sided permutation, unpaired)")
for name, suffix in evals:
    x = pooled(suffix)
    print(f"-- {name}")
    for k in K:
        print(diff_line(k, "ours", x[("ours", k)], "rl", x[("rl", k)]))
print("== each half alone (train ASR %, mean action): does seeds 5-9 repeat seeds 0-4?")
for d, s in HALVES:
    x = per_seed(d, task=T, seeds=s)
    print(f"seeds {s.start}-{s.stop - 1}: " + diff_line("train_asr", "ours", x[("ours", "train_asr")], "rl", x[("rl", "train_asr")]))
x = pooled("")
print("== seeds with train ASR < 5 % (mean action): "
      f"ours {sum(v < 5 for v in x[('ours', 'train_asr')])}/10  rl {sum(v < 5 for v in x[('rl', 'train_asr')])}/10")


def series(d, run, tag="Episode/success_rate"):
    return curve(f"{d}/curves_{T}_10min.csv.gz", f"{T}_{run}:{tag}")


print(f"== ours' CP gate (mean success EMA > {GATE}): first open iteration, iterations open (= CP updates), "
      "MPO-to-handle distance at the end, final train ASR (mean action)")
opened, asr_open, asr_closed = [], [], []
for d, seeds in HALVES:
    asr = per_seed(d, task=T, seeds=seeds)[("ours", "train_asr")]
    for s, a in zip(seeds, asr):
        ms = series(d, f"ours_s{s}", "Affordance/mean_success")
        open_its = [i for i, v in sorted(ms.items()) if v > GATE]
        mpo = series(d, f"ours_s{s}", "Affordance/mpo_handle_distance")
        last = max(mpo)
        first = open_its[0] if open_its else None
        (asr_open if open_its else asr_closed).append(a)
        print(f"ours s{s}: gate first open at {first!s:>4s}, open in {len(open_its):3d} of {len(ms)} iterations, "
              f"MPO-to-handle {mpo[last]:.3f} m at iteration {last}, train ASR {a:5.1f}")
print(f"-- gate opened in {len(asr_open)}/10 seeds: train ASR {fmt(asr_open) if len(asr_open) > 1 else asr_open}; "
      f"never opened: {fmt(asr_closed) if len(asr_closed) > 1 else asr_closed}"
      + (f"; p {permutation_p_value(asr_open, asr_closed):.3f}" if asr_open and asr_closed else ""))
rl_max = []
for d, seeds in HALVES:
    for s in seeds:
        ms = series(d, f"rl_s{s}", "Affordance/mean_success")
        rl_max.append(max(ms.values()) if ms else float("nan"))
print("-- rl's mean success EMA (the same statistic; rl has no CP to gate), maximum over the run per seed: "
      + " ".join(f"{v:.3f}" for v in rl_max))

print("== training success (stochastic policy, %, mean over the window), seeds 0-9")
S = {(m, s): series(d, f"{m}_s{s}") for d, seeds in HALVES for m in ("ours", "rl") for s in seeds}
n_ours = min(max(v) for (m, _), v in S.items() if m == "ours") + 1
for a, b in ((0, 50), (50, 100), (100, 200), (200, 300), (n_ours - 50, n_ours)):
    X = [100 * np.mean([v for i, v in S[("ours", s)].items() if a <= i < b]) for s in range(10)]
    Y = [100 * np.mean([v for i, v in S[("rl", s)].items() if a <= i < b]) for s in range(10)]
    print(f"iterations {a:3d}-{b:3d}: ours {fmt(X)}  rl {fmt(Y)}  p {permutation_p_value(X, Y):.2f}")

print("== where an iteration goes, seeds 5-9 (ms per iteration, perf10/*.json; 352 envs x 16 steps; ten processes "
      "under MPS; ours' cp_update is the part the PPO update did not hide)")
for m in ("ours", "rl"):
    print_perf(sorted(glob.glob(f"{DNEW}/perf10/perf_{T}_{m}_s*.json")))
