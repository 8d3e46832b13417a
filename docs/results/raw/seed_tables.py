"""Per-seed ASR / MP (%) of the eval folders under docs/results/raw, for the sessions' compare.py scripts."""
import csv
import gzip
import os

K = ("train_asr", "test_asr", "train_mp", "test_mp")


def row_of(d):
    """``{metric: percent}`` of one eval folder (its results.csv, or results.md where only that was kept)."""
    if os.path.exists(f"{d}/results.csv"):
        row = list(csv.DictReader(open(f"{d}/results.csv")))[-1]
        return {k: 100 * float(row[k + "_mean"]) for k in K}
    lines = [l for l in open(f"{d}/results.md") if l.startswith("|")]  # session 37 kept only the Markdown
    hdr = [h.strip() for h in lines[0].strip("|\n").split("|")]
    val = [h.strip() for h in lines[-1].strip("|\n").split("|")]
    return {k: float(val[hdr.index(k)].split()[0]) for k in K}


def per_seed(d, suffix="", task="pull_drawer", seeds=range(5), methods=("ours", "rl")):
    """``{(method, metric): [per-seed percent]}`` for each method of ``d/eval_<task>_<method>_s<seed><suffix>``."""
    out = {}
    for m in methods:
        rows = [row_of(f"{d}/eval_{task}_{m}_s{s}{suffix}") for s in seeds]
        for k in K:
            out[(m, k)] = [r[k] for r in rows]
    return out


def fmt(X):
    """``mean ± std [per seed]`` of per-seed percents."""
    import numpy as np

    return f"{np.mean(X):5.1f} ± {np.std(X, ddof=1):4.1f} {[round(float(v), 1) for v in X]}"


def diff_line(k, a, X, b, Y):
    """``k a <fmt(X)>  b <fmt(Y)>  diff <mean X - mean Y>  p <two-sided permutation p, unpaired>``: one metric
    ``k`` of two groups of per-seed percents labelled ``a`` and ``b``."""
    import numpy as np

    from warp_afford.metrics import permutation_p_value

    return f"{k:9s} {a} {fmt(X)}  {b} {fmt(Y)}  diff {np.mean(X) - np.mean(Y):+5.1f}  p {permutation_p_value(X, Y):.3f}"


def print_ours_vs_rl(x):
    """One line per metric of :func:`per_seed`'s ``x``: ours, rl, their difference and the permutation p."""
    for k in K:
        print(diff_line(k, "ours", x[("ours", k)], "rl", x[("rl", k)]))


def print_low_seeds(rounds):
    """``name: ours n/5  rl n/5`` for each ``(name, eval folder)``: the seeds below 5 % train ASR (mean action)."""
    for name, d, task in rounds:
        x = per_seed(d, task=task)
        print(f"{name}: ours {sum(v < 5 for v in x[('ours', 'train_asr')])}/5  rl {sum(v < 5 for v in x[('rl', 'train_asr')])}/5")


def print_perf(files):
    """One line per ``perf_<task>_<method>_s<seed>.json`` of ``train/run.py --profile``: ms per iteration of
    each stage, their sum, env-steps/s and the iterations the run reached."""
    import json

    for f in files:
        p = json.load(open(f))
        parts = "  ".join(f"{k} {v:4.0f}" for k, v in p["ms_per_iteration"].items())
        print(f"{os.path.basename(f)[5:-5]:17s} {parts}  sum {sum(p['ms_per_iteration'].values()):5.0f}  "
              f"env-steps/s {p['env_steps_per_s']:6.0f}  iterations {p['iterations_timed'] + 1}")


def curve(path, column):
    """``{iteration: value}`` of one column (``<task>_<run>:<tag>``) of a curves CSV of ``train/curves.py``."""
    with gzip.open(path, "rt") if path.endswith(".gz") else open(path) as f:
        rows = list(csv.reader(f))
    c = rows[0].index(column)
    return {int(r[0]): float(r[c]) for r in rows[1:] if r[c] != ""}


def paired_sign_flip_p(d, max_exact=16, samples=100_000, seed=0):
    """Two-sided sign-flip p of the mean of paired differences ``d``: exact (all 2^n flips) for
    n <= ``max_exact``, else ``samples`` random flips (plus the observed one)."""
    import numpy as np

    d = np.asarray(d, float)
    obs = abs(d.mean())
    if d.size <= max_exact:
        flips = np.array(np.meshgrid(*[[1, -1]] * len(d))).reshape(len(d), -1).T
        return float(np.mean(np.abs((flips * d).mean(1)) >= obs - 1e-12))
    flips = np.random.default_rng(seed).choice([-1.0, 1.0], size=(samples, d.size))
    return float((1 + np.sum(np.abs((flips * d).mean(1)) >= obs - 1e-12)) / (samples + 1))


def print_ablations(d, runs, conditions=("none", "map", "mpo", "both", "map_shuffled")):
    """Train ASR (%) of each ``eval.py --ablate`` condition of each ``(name, prefix)`` in ``runs``, from
    ``d/<prefix>_<condition>/per_object.csv``, against the unablated ``<prefix>_none``: the change, the
    objects worse / better / same, and the sign-flip p of the paired per-object differences. Conditions
    not evaluated are skipped."""
    import numpy as np

    def per_object(folder):
        rows = list(csv.DictReader(open(f"{d}/{folder}/per_object.csv")))
        return {r["object"]: float(r["rate"]) for r in rows}, rows[0]["maps"], int(rows[0]["episodes"])

    print("train ASR (%) per condition; change against the unablated checkpoint, paired over the objects")
    for name, prefix in runs:
        if not os.path.exists(f"{d}/{prefix}_none/per_object.csv"):
            continue
        base, maps, eps = per_object(f"{prefix}_none")
        print(f"== {name}: {len(base)} train objects x {eps} episodes, unablated ({maps}) "
              f"{100 * np.mean(list(base.values())):.1f}")
        for c in conditions[1:]:
            if not os.path.exists(f"{d}/{prefix}_{c}/per_object.csv"):
                continue
            x, maps, _ = per_object(f"{prefix}_{c}")
            diff = np.array([x[o] - base[o] for o in base])
            print(f"--ablate {c:12s} ({maps}): {100 * np.mean(list(x.values())):5.1f}  change {100 * diff.mean():+6.1f}  "
                  f"objects worse / better / same {int((diff < 0).sum())} / {int((diff > 0).sum())} / "
                  f"{int((diff == 0).sum())}  p {paired_sign_flip_p(diff):.4f}")
