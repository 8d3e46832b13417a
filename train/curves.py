"""Learning curves of training runs as one CSV (and a per-window summary), from their TensorBoard logs.

    python train/curves.py RUN_DIR [RUN_DIR ...] --out curves.csv [--tag Episode/success_rate] [--window 50]

Each RUN_DIR is a ``train/run.py --log-dir`` (every ``events.out.tfevents.*`` in it is read, so a
run continued with ``--resume`` over several processes is one curve). The CSV has one row per
iteration and one column per run and tag; the printed summary gives each run's mean over windows
of ``--window`` iterations (what the results tables quote), and for runs that log the learning
rate and ``Loss/kl_mean`` a schedule line: the share of updates that ended at the schedule's floor
(the run's ``--lr-min`` from its ``run_info.json``, else rsl-rl's 1e-5), the median ``kl_mean`` of
those and of the others, and the median ``kl_start`` (``--stats-out`` writes them as CSV).
"""

from __future__ import annotations

import argparse
import csv
import glob
import os

DEFAULT_TAGS = ("Episode/success_rate", "Train/mean_reward", "Affordance/mean_success", "Loss/learning_rate",
                "Loss/kl_start", "Loss/kl_mean", "Loss/value", "Policy/mean_std", "Loss/value_target_std",
                "Loss/mu_beyond_clip", "Affordance/mpo_handle_distance", "Affordance/cp_updated",
                "Episode/success_rate_*", "Reward/*")
"""A tag ending in ``*`` stands for every logged tag that starts with the rest (here the per-family
success rates, ``Episode/success_rate_<family>``, logged when a run holds several object families,
and the reward's terms, ``Reward/<term>``, each one's mean per env-step)."""


def read_run(run_dir: str, tags) -> dict[str, dict[int, float]]:
    """``{tag: {iteration: value}}`` of one run directory (later files win on repeated steps)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(glob.glob(os.path.join(run_dir, "**", "events.out.tfevents.*"), recursive=True))
    if not files:
        raise FileNotFoundError(f"no TensorBoard event files under {run_dir!r} (is it a train/run.py --log-dir?)")
    out: dict[str, dict[int, float]] = {t: {} for t in tags if not t.endswith("*")}
    for f in files:
        ea = EventAccumulator(f, size_guidance={"scalars": 0})
        ea.Reload()
        have = ea.Tags().get("scalars", [])
        for t in tags:
            for h in sorted(h for h in have if (h.startswith(t[:-1]) if t.endswith("*") else h == t)):
                out.setdefault(h, {}).update({e.step: float(e.value) for e in ea.Scalars(h)})
    return out


def schedule_stats(run: dict[str, dict[int, float]], lr_min: float | None = None) -> dict | None:
    """Where a run's adaptive schedule ended its updates: ``updates`` (with a logged rate and KL),
    ``floor_share`` (rate <= 1.01 x ``lr_min``), the median ``kl_mean`` of the updates at the floor and
    of the rest (NaN for none), and the median ``kl_start`` (NaN when not logged); None without both tags."""
    import statistics

    from warp_afford.ppo import RSL_LR_MIN

    lr_min = RSL_LR_MIN if lr_min is None else lr_min
    lr, kl = run.get("Loss/learning_rate") or {}, run.get("Loss/kl_mean") or {}
    steps = sorted(set(lr) & set(kl))
    if not steps:
        return None
    at = [kl[s] for s in steps if lr[s] <= 1.01 * lr_min]
    above = [kl[s] for s in steps if lr[s] > 1.01 * lr_min]
    med = lambda v: statistics.median(v) if v else float("nan")  # noqa: E731
    return dict(updates=len(steps), floor_share=len(at) / len(steps), kl_mean_at_floor=med(at),
                kl_mean_above_floor=med(above), kl_start=med(list((run.get("Loss/kl_start") or {}).values())))


def run_lr_min(run_dir: str) -> float | None:
    """The run's schedule floor from its run_info.json (``lr_min``, since session 34); None (rsl-rl's) else."""
    import json

    try:
        with open(os.path.join(run_dir, "run_info.json")) as fh:
            v = json.load(fh).get("lr_min")
        return None if v is None else float(v)
    except (OSError, ValueError):
        return None


def window_means(values: dict[int, float], window: int) -> list[float]:
    steps = sorted(values)
    return [sum(values[s] for s in steps[i:i + window]) / len(steps[i:i + window]) for i in range(0, len(steps), window)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True, help="CSV path")
    p.add_argument("--tag", action="append", default=None, help=f"scalar tags (default: {', '.join(DEFAULT_TAGS)})")
    p.add_argument("--window", type=int, default=50, help="iterations per summary window")
    p.add_argument("--stats-out", default=None, help="CSV of each run's schedule statistics (see above)")
    args = p.parse_args(argv)
    if args.window < 1:
        raise SystemExit(f"--window must be >= 1, got {args.window}")
    tags = tuple(args.tag or DEFAULT_TAGS)
    names = [os.path.basename(os.path.normpath(r)) for r in args.runs]
    data = {n: read_run(r, tags) for n, r in zip(names, args.runs)}
    stats = {n: schedule_stats(data[n], run_lr_min(r)) for n, r in zip(names, args.runs)}
    cols = [(n, t) for n in names for t in data[n] if data[n][t]]
    last = max((max(v) for n in names for v in data[n].values() if v), default=-1)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["iteration"] + [f"{n}:{t}" for n, t in cols])
        for i in range(last + 1):
            w.writerow([i] + [f"{data[n][t][i]:.6g}" if i in data[n][t] else "" for n, t in cols])
    t0 = tags[0]
    for n in names:
        v = data[n][t0]
        print(f"{n}: {len(v)} iterations; {t0} per {args.window}: " + " ".join(f"{m:.3f}" for m in window_means(v, args.window)))
        for t in data[n]:
            if t.startswith(t0 + "_") and data[n][t]:  # the per-family rates under the overall one
                print(f"  {t[len(t0) + 1:]}: " + " ".join(f"{m:.3f}" for m in window_means(data[n][t], args.window)))
    for n in names:
        st = stats[n]
        if st is not None:
            print(f"{n}: schedule: {st['floor_share']:.0%} of {st['updates']} updates ended at the floor; median kl_mean "
                  f"{st['kl_mean_at_floor']:.4f} there, {st['kl_mean_above_floor']:.4f} above; median kl_start "
                  f"{st['kl_start']:.1e}")
    if args.stats_out:
        rows = [dict(run=n, **st) for n, st in stats.items() if st is not None]
        with open(args.stats_out, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["run", "updates", "floor_share", "kl_mean_at_floor", "kl_mean_above_floor",
                                                "kl_start"])
            w.writeheader()
            w.writerows(rows)
    print(f"wrote {args.out}")
    return data


if __name__ == "__main__":
    from warp_afford.cli import run_cli

    run_cli(main)
