"""Prepared in session 47 for plan step 0: from a bench_compile_sizes.py JSON with the four variants
(--max-backward dense,critical --first-layer-kernel off,on) at several --sizes, each variant's
fwd+bwd ms and its speedup on dense without the kernels per size, and the smallest size from which
critical + kernels beat dense at every larger size measured: the value for train/run.py's
FAST_UPDATE_MINIBATCH (samples per PPO minibatch). Run from the repository root:
python docs/results/raw/prepared/fast_threshold.py CS.json [CS2.json ...]
(several files: rows pooled, the last row of a (size, variant) wins; session 46's
raw/session46/encoder/cs_fl704.json gives 8184)."""
import json
import sys

rows = {}
for path in sys.argv[1:]:
    d = json.load(open(path))
    for r in d["rows"] if isinstance(d, dict) else d:
        if r.get("compile_mode", "default") == "default":  # inductor's default mode, as training runs it
            rows[(r["batch"], r["max_backward"], r["first_layer_kernel"])] = r["fwd_bwd_ms"]
sizes = sorted({b for b, _, _ in rows})
variants = [("dense", "off"), ("critical", "off"), ("dense", "on"), ("critical", "on")]
print("size  " + "  ".join(f"{m}+{k:3s} ms (x)" for m, k in variants))
wins = {}
for b in sizes:
    base = rows.get((b, "dense", "off"))
    cells = []
    for m, k in variants:
        v = rows.get((b, m, k))
        cells.append(" " * 20 if v is None else f"{v:8.2f} ({base / v if base else float('nan'):4.2f}x)    ")
    print(f"{b:5d} " + "  ".join(cells))
    fast = rows.get((b, "critical", "on"))
    if base is not None and fast is not None:
        wins[b] = fast < base
threshold = None
for b in sorted(wins, reverse=True):  # walk down from the largest size while critical + kernels win
    if not wins[b]:
        break
    threshold = b
print(f"critical + kernels beat dense from {threshold} samples per minibatch up" if threshold is not None
      else "critical + kernels beat dense at no measured size up to the largest")
