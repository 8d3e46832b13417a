"""Evaluation metrics of RLAfford: per-object success, ASR, MP, aggregation over seeds, tables.

* ASR (average success rate): mean over objects of the per-object success rate (each object counts once,
  however many episodes it had).
* MP (master percentage): share of objects whose success rate is >= 50 %.
* Over seeds: mean and sample standard deviation (``ddof=1``; 0 for a single seed) of a per-seed metric.
* Between methods: the difference of the seed means and a two-sided permutation p-value
  (:func:`permutation_p_value`: exact over all relabellings of the seeds for the few seeds RL
  papers have; 3 vs 3 seeds cannot go below p = 0.1).

Rates are fractions in [0, 1]; tables print percentages by default.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "MeanStd",
    "ObjectSuccess",
    "aggregate_seeds",
    "asr",
    "compare_methods",
    "episode_success_table",
    "family_rows",
    "format_markdown_table",
    "mp",
    "object_rows",
    "permutation_p_value",
    "rates_by_split",
    "seed_metrics",
    "summary_rows",
    "write_csv_table",
    "write_markdown_table",
]


@dataclass(frozen=True)
class ObjectSuccess:
    """One row of the per-object table."""

    object_id: Hashable
    split: str
    episodes: int
    successes: int

    @property
    def rate(self) -> float:
        return self.successes / self.episodes


@dataclass(frozen=True)
class MeanStd:
    mean: float
    std: float
    n: int

    def format(self, scale: float = 100.0, digits: int = 1) -> str:
        if math.isnan(self.std):  # one seed: no spread to show
            return f"{self.mean * scale:.{digits}f} (n={self.n})"
        return f"{self.mean * scale:.{digits}f} ± {self.std * scale:.{digits}f}"


def _to_list(x: Any) -> list:
    if hasattr(x, "detach"):  # torch tensor without importing torch
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return x.reshape(-1).tolist()
    return list(x)


def episode_success_table(
    object_ids: Sequence[Hashable] | Any,
    successes: Sequence[bool] | Any,
    split: Mapping[Hashable, str] | Sequence[str] | str | None = None,
) -> list[ObjectSuccess]:
    """Per-object success rates from per-episode results.

    Args:
        object_ids: ``[M]`` object of each episode (any hashable; tensors/arrays accepted).
        successes: ``[M]`` success flag of each episode (bool / 0-1).
        split: object -> split name (``{"door_1": "train", ...}``), or ``[M]`` split per episode, or one name
            for all; ``None`` -> ``"all"``. Objects missing from a mapping raise ``KeyError``.

    Returns:
        rows sorted by split (first appearance) then object (first appearance).
    """
    ids = _to_list(object_ids)
    succ = [bool(s) for s in _to_list(successes)]
    if len(ids) != len(succ):
        raise ValueError(f"{len(ids)} object ids but {len(succ)} success flags")
    if split is None or isinstance(split, str):
        name = "all" if split is None else split
        splits = [name] * len(ids)
    elif isinstance(split, Mapping):
        splits = [str(split[i]) for i in ids]
    else:
        splits = [str(s) for s in _to_list(split)]
        if len(splits) != len(ids):
            raise ValueError("a per-episode split must have one entry per episode")
    counts: dict[tuple[str, Hashable], list[int]] = {}
    split_order: dict[str, int] = {}
    obj_split: dict[Hashable, str] = {}
    for oid, s, ok in zip(ids, splits, succ):
        if obj_split.setdefault(oid, s) != s:
            raise ValueError(f"object {oid!r} appears in splits {obj_split[oid]!r} and {s!r}")
        split_order.setdefault(s, len(split_order))
        c = counts.setdefault((s, oid), [0, 0])
        c[0] += 1
        c[1] += int(ok)
    keys = sorted(counts, key=lambda k: split_order[k[0]])  # stable: objects keep first-appearance order
    return [ObjectSuccess(oid, s, counts[(s, oid)][0], counts[(s, oid)][1]) for s, oid in keys]


def rates_by_split(table: Iterable[ObjectSuccess]) -> dict[str, dict[Hashable, float]]:
    """``{split: {object_id: rate}}``."""
    out: dict[str, dict[Hashable, float]] = {}
    for row in table:
        out.setdefault(row.split, {})[row.object_id] = row.rate
    return out


def _rates(rates: Mapping[Hashable, float] | Iterable[float] | Iterable[ObjectSuccess]) -> np.ndarray:
    values = rates.values() if isinstance(rates, Mapping) else rates
    arr = [v.rate if isinstance(v, ObjectSuccess) else float(v) for v in _to_list(values)]
    return np.asarray(arr, dtype=np.float64)


def asr(rates: Mapping[Hashable, float] | Iterable[float] | Iterable[ObjectSuccess]) -> float:
    """Average success rate: mean of the per-object rates (nan for no objects)."""
    r = _rates(rates)
    return float(r.mean()) if r.size else math.nan


def mp(rates: Mapping[Hashable, float] | Iterable[float] | Iterable[ObjectSuccess], threshold: float = 0.5) -> float:
    """Master percentage: share of objects with rate >= ``threshold`` (nan for no objects)."""
    r = _rates(rates)
    return float((r >= threshold - 1e-12).mean()) if r.size else math.nan


def seed_metrics(table: Iterable[ObjectSuccess], threshold: float = 0.5) -> dict[str, float | int]:
    """``{"<split>_asr": .., "<split>_mp": .., "<split>_objects": n}`` for one seed's table."""
    out: dict[str, float | int] = {}
    for s, rates in rates_by_split(table).items():
        out[f"{s}_asr"] = asr(rates)
        out[f"{s}_mp"] = mp(rates, threshold)
        out[f"{s}_objects"] = len(rates)
    return out


def aggregate_seeds(per_seed: Sequence[Mapping[str, float]], ddof: int = 1) -> dict[str, MeanStd]:
    """Mean and standard deviation over seeds of every metric present in all seeds."""
    if not per_seed:
        return {}
    keys = [k for k in per_seed[0] if all(k in d for d in per_seed)]
    out: dict[str, MeanStd] = {}
    for k in keys:
        v = np.asarray([float(d[k]) for d in per_seed], dtype=np.float64)
        std = float(v.std(ddof=ddof)) if v.size > ddof else float("nan")  # no spread from one seed
        out[k] = MeanStd(float(v.mean()), std, int(v.size))
    return out


def summary_rows(
    results: Mapping[str, Mapping[str, Sequence[Mapping[str, float]]]],
    metrics: Sequence[str] = ("train_asr", "test_asr", "train_mp", "test_mp"),
    ddof: int = 1,
) -> list[dict[str, Any]]:
    """Rows ``{"task", "method", "seeds", <metric>: MeanStd, ...}`` from ``{task: {method: [per-seed metrics]}}``."""
    rows = []
    for task, methods in results.items():
        for method, seeds in methods.items():
            agg = aggregate_seeds(seeds, ddof=ddof)
            row: dict[str, Any] = {"task": task, "method": method, "seeds": len(seeds)}
            for m in metrics:
                row[m] = agg.get(m)
            rows.append(row)
    return rows


def family_rows(per_object: Iterable[Mapping[str, Any]], splits: Sequence[str] = ("train", "test"),
                ddof: int = 1) -> list[dict[str, Any]]:
    """ASR per object family: rows ``{"task", "method", "family", "seeds", "objects", "<split>_asr": MeanStd}``.

    ``per_object``: rows with ``task``, ``variant`` (the method), ``checkpoint`` (one per seed),
    ``split``, ``family`` and ``rate``, as ``train/eval.py`` writes them to ``per_object.csv``. A
    seed's family ASR is :func:`asr` over that family's objects in the split; the row holds
    :func:`aggregate_seeds` of them. Only tasks whose objects span several families get rows; rows
    without a family are left out. ``objects`` counts the family's objects over the splits (of one seed)."""
    by: dict[tuple, dict[str, dict[str, list[float]]]] = {}  # (task, method, family) -> checkpoint -> split -> rates
    fams: dict[str, set] = {}
    for r in per_object:
        fam = str(r.get("family") or "")
        if not fam:
            continue
        fams.setdefault(str(r["task"]), set()).add(fam)
        key = (str(r["task"]), str(r["variant"]), fam)
        by.setdefault(key, {}).setdefault(str(r["checkpoint"]), {}).setdefault(str(r["split"]), []).append(float(r["rate"]))
    out: list[dict[str, Any]] = []
    for (task, method, fam), per_ck in sorted(by.items()):
        if len(fams[task]) < 2:
            continue
        seeds = [{f"{sp}_asr": asr(rates) for sp, rates in ck.items()} for ck in per_ck.values()]
        agg = aggregate_seeds(seeds, ddof=ddof)
        objects = sum(len(rates) for rates in next(iter(per_ck.values())).values())
        out.append({"task": task, "method": method, "family": fam, "seeds": len(seeds), "objects": objects,
                    **{f"{sp}_asr": agg.get(f"{sp}_asr") for sp in splits}})
    return out


def permutation_p_value(a: Sequence[float], b: Sequence[float], *, max_exact: int = 200_000,
                        samples: int = 20_000, seed: int = 0) -> float:
    """Two-sided permutation p-value of ``mean(a) - mean(b)``: the share of the ways to relabel the
    pooled values into groups of ``len(a)`` and ``len(b)`` whose absolute mean difference is at
    least the observed one. Exact (every relabelling, the observed one included) when there are at
    most ``max_exact`` of them, else ``samples`` random relabellings plus the observed one.
    ``nan`` if either group is empty."""
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.size == 0 or y.size == 0:
        return float("nan")
    pooled = np.concatenate([x, y])
    n, k = pooled.size, x.size
    total = pooled.sum()
    observed = abs(x.mean() - y.mean())
    tol = 1e-12 * max(1.0, float(np.abs(pooled).max()))

    def diff(sum_a):
        return abs(sum_a / k - (total - sum_a) / (n - k))

    if math.comb(n, k) <= max_exact:
        hits = sum(diff(pooled[list(idx)].sum()) >= observed - tol for idx in itertools.combinations(range(n), k))
        return float(hits) / math.comb(n, k)
    rng = np.random.default_rng(seed)
    hits = 1 + sum(diff(pooled[rng.permutation(n)[:k]].sum()) >= observed - tol for _ in range(samples))
    return float(hits) / (samples + 1)


def compare_methods(
    results: Mapping[str, Mapping[str, Sequence[Mapping[str, float]]]],
    baseline: str = "rl",
    metrics: Sequence[str] = ("train_asr", "test_asr", "train_mp", "test_mp"),
) -> list[dict[str, Any]]:
    """Every method against ``baseline`` per task and metric: rows ``{"task", "method",
    "baseline", "metric", "seeds" ("n vs m"), "difference" (of the seed means, a fraction),
    "p_value"}`` (:func:`permutation_p_value` over the per-seed values). Tasks without the
    baseline give no rows."""
    rows = []
    for task, methods in results.items():
        if baseline not in methods:
            continue
        for method, seeds in methods.items():
            if method == baseline:
                continue
            for m in metrics:
                a = [float(d[m]) for d in seeds if m in d]
                b = [float(d[m]) for d in methods[baseline] if m in d]
                if not a or not b:
                    continue
                rows.append({"task": task, "method": method, "baseline": baseline, "metric": m,
                             "seeds": f"{len(a)} vs {len(b)}", "difference": float(np.mean(a) - np.mean(b)),
                             "p_value": permutation_p_value(a, b)})
    return rows


def _cell(v: Any, scale: float, digits: int) -> str:
    if v is None:
        return "-"
    if isinstance(v, MeanStd):
        return v.format(scale, digits)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v * scale:.{digits}f}"
    return str(v)


def _columns(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None) -> list[str]:
    if columns is not None:
        return list(columns)
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    return cols


def format_markdown_table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[str] | None = None,
    scale: float = 100.0,
    digits: int = 1,
) -> str:
    """Markdown table. Floats and :class:`MeanStd` are multiplied by ``scale`` (percent) and rounded;
    ints and strings are printed as they are; ``None`` -> ``-``."""
    cols = _columns(rows, columns)
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r.get(c), scale, digits) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def write_markdown_table(
    path: str,
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[str] | None = None,
    title: str | None = None,
    scale: float = 100.0,
    digits: int = 1,
) -> str:
    """Write :func:`format_markdown_table` (with an optional ``## title``) to ``path``; returns the text."""
    text = format_markdown_table(rows, columns, scale, digits)
    if title:
        text = f"## {title}\n\n{text}"
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return text


def write_csv_table(path: str, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> str:
    """CSV with raw values (fractions, not percent). A :class:`MeanStd` column ``c`` becomes ``c_mean``,
    ``c_std`` and ``c_n``. Per-object tables: pass :func:`object_rows`. Returns the text written."""
    cols = _columns(rows, columns)
    header: list[str] = []
    for c in cols:
        if any(isinstance(r.get(c), MeanStd) for r in rows):
            header += [f"{c}_mean", f"{c}_std", f"{c}_n"]
        else:
            header.append(c)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        out: list[Any] = []
        for c in cols:
            v = r.get(c)
            if any(isinstance(rr.get(c), MeanStd) for rr in rows):
                out += [repr(v.mean), repr(v.std), v.n] if isinstance(v, MeanStd) else ["", "", ""]
            elif isinstance(v, float):
                out.append(repr(v))
            else:
                out.append("" if v is None else v)
        w.writerow(out)
    text = buf.getvalue()
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(text)
    return text


def object_rows(table: Iterable[ObjectSuccess]) -> list[dict[str, Any]]:
    """Per-object rows for the table writers: object, split, episodes, successes, rate."""
    return [
        {"object": r.object_id, "split": r.split, "episodes": r.episodes, "successes": r.successes, "rate": r.rate}
        for r in table
    ]

