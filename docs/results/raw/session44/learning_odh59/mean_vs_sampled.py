"""Session 44 (CPU, after the round): why a run whose training success is high can score 0 with the
mean action. For each of the 20 handle_weight=0 runs (session 41's seeds 0-4, this round's 5-9): train
ASR with the mean action and with sampled actions, training success (stochastic policy) over the last
50 iterations, the share of Gaussian means beyond the env's clip (|mu| > 1, ``Loss/mu_beyond_clip``)
and the policy std over the last 50 iterations, and ours' CP-gate iterations. Then the Spearman
correlations over the 20 runs. Run from the repository root:
python docs/results/raw/session44/learning_odh59/mean_vs_sampled.py > docs/results/raw/session44/learning_odh59/mean_vs_sampled.txt"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import curve, row_of  # noqa: E402

T = "open_door"
ROUNDS = (("docs/results/raw/session41/learning_odh", range(0, 5)),
          ("docs/results/raw/session44/learning_odh59", range(5, 10)))


def last(d, run, tag, n=50):
    c = curve(f"{d}/curves_{T}_10min.csv.gz", f"{T}_{run}:{tag}")
    its = sorted(c)
    return float(np.mean([c[i] for i in its[-n:]])), its[-1]


def rank(x):
    return np.argsort(np.argsort(x)).astype(float)


def spearman(x, y):
    return float(np.corrcoef(rank(np.asarray(x)), rank(np.asarray(y)))[0, 1])


rows = []
print("run      | train ASR mean / sampled | training success, last 50 it | means beyond clip, last 50 | std, last 50 | CP-gate iterations")
for d, seeds in ROUNDS:
    for m in ("ours", "rl"):
        for s in seeds:
            run = f"{m}_s{s}"
            a_mean = row_of(f"{d}/eval_{T}_{run}")["train_asr"]
            a_samp = row_of(f"{d}/eval_{T}_{run}_sample")["train_asr"]
            succ, it = last(d, run, "Episode/success_rate")
            beyond, _ = last(d, run, "Loss/mu_beyond_clip")
            std, _ = last(d, run, "Policy/mean_std")
            gate = ""
            if m == "ours":
                g = curve(f"{d}/curves_{T}_10min.csv.gz", f"{T}_{run}:Affordance/mean_success")
                gate = f"{sum(v > 0.1 for v in g.values())} of {it + 1}"
            rows.append((a_mean, a_samp, 100 * succ, 100 * beyond, std))
            print(f"{run:8s} | {a_mean:5.1f} / {a_samp:5.1f}            | {100 * succ:5.1f}                        "
                  f"| {100 * beyond:5.1f} %                    | {std:.3f}        | {gate}")
A = np.array(rows)
gap = A[:, 1] - A[:, 0]
print("== Spearman over the 20 runs")
print(f"sampled - mean ASR vs means beyond clip: {spearman(gap, A[:, 3]):+.2f}")
print(f"mean-action ASR vs means beyond clip:    {spearman(A[:, 0], A[:, 3]):+.2f}")
print(f"sampled ASR vs training success:         {spearman(A[:, 1], A[:, 2]):+.2f}")
print(f"mean-action ASR vs training success:     {spearman(A[:, 0], A[:, 2]):+.2f}")
