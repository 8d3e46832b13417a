"""Per-seed ASR / MP (%) of the eval folders under docs/results/raw, for the sessions' compare.py scripts."""
import csv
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


def per_seed(d, suffix="", task="pull_drawer", seeds=range(5)):
    """``{(method, metric): [per-seed percent]}`` for ours and rl of ``d/eval_<task>_<method>_s<seed><suffix>``."""
    out = {}
    for m in ("ours", "rl"):
        rows = [row_of(f"{d}/eval_{task}_{m}_s{s}{suffix}") for s in seeds]
        for k in K:
            out[(m, k)] = [r[k] for r in rows]
    return out
