"""Session 39 (CPU): training success (stochastic policy, per iteration) of ours vs rl over the same
iteration windows, not the same minutes (ours' CP update makes its iterations slower). Run from the
repository root: python docs/results/raw/session39/equal_iterations.py > docs/results/raw/session39/equal_iterations.txt"""
import csv
import gzip

import numpy as np

from warp_afford.metrics import permutation_p_value

for name, path in (("s37 -> s38 PopArt (20 min)", "docs/results/raw/session38/learning20/curves_pull_drawer.csv.gz"),
                   ("s39 PopArt + bound 1e-2 (15 min)", "docs/results/raw/session39/learning_bl/curves_pull_drawer_15min.csv.gz")):
    rows = list(csv.reader(gzip.open(path, "rt")))
    hdr = rows[0]

    def series(run):
        c = hdr.index(f"pull_drawer_{run}:Episode/success_rate")
        return {int(r[0]): float(r[c]) for r in rows[1:] if r[c] != ""}

    S = {(m, s): series(f"{m}_s{s}") for m in ("ours", "rl") for s in range(5)}
    n_ours = min(max(v) for (m, _), v in S.items() if m == "ours") + 1
    n_rl = min(max(v) for (m, _), v in S.items() if m == "rl") + 1
    print(f"== {name}: iterations per run, ours >= {n_ours}, rl >= {n_rl}; training success (%) per window, seeds")
    for a, b in ((0, 200), (200, 400), (400, 600), (n_ours - 100, n_ours)):
        X = [100 * np.mean([S[("ours", s)][i] for i in range(a, b) if i in S[("ours", s)]]) for s in range(5)]
        Y = [100 * np.mean([S[("rl", s)][i] for i in range(a, b) if i in S[("rl", s)]]) for s in range(5)]
        print(f"iterations {a:3d}-{b:3d}: ours {np.mean(X):5.1f} {[round(float(x), 1) for x in X]}  "
              f"rl {np.mean(Y):5.1f} {[round(float(y), 1) for y in Y]}  p {permutation_p_value(X, Y):.2f}")
