"""ASR / MP and tables on a hand-made results table (exact numbers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from warp_afford.metrics import (
    aggregate_seeds,
    asr,
    episode_success_table,
    format_markdown_table,
    mp,
    object_rows,
    rates_by_split,
    seed_metrics,
    summary_rows,
    write_csv_table,
    write_markdown_table,
)

# train: A 2/4 = 0.5, B 3/4 = 0.75, C 0/2 = 0;  test: D 1/4 = 0.25, E 2/2 = 1.0
EPISODES = [
    ("A", 1), ("B", 1), ("C", 0), ("D", 1), ("E", 1),
    ("A", 1), ("B", 1), ("C", 0), ("D", 0), ("E", 1),
    ("A", 0), ("B", 1), ("D", 0),
    ("A", 0), ("B", 0), ("D", 0),
]  # fmt: skip
SPLIT = {"A": "train", "B": "train", "C": "train", "D": "test", "E": "test"}


def _table():
    ids = [o for o, _ in EPISODES]
    succ = [s for _, s in EPISODES]
    return episode_success_table(ids, succ, SPLIT)


def test_episode_success_table():
    table = _table()
    assert [(r.object_id, r.split, r.episodes, r.successes) for r in table] == [
        ("A", "train", 4, 2),
        ("B", "train", 4, 3),
        ("C", "train", 2, 0),
        ("D", "test", 4, 1),
        ("E", "test", 2, 2),
    ]
    assert rates_by_split(table) == {"train": {"A": 0.5, "B": 0.75, "C": 0.0}, "test": {"D": 0.25, "E": 1.0}}


def test_asr_mp_exact():
    rates = rates_by_split(_table())
    assert asr(rates["train"]) == pytest.approx(1.25 / 3, abs=1e-15)  # not the episode-weighted 5/10
    assert mp(rates["train"]) == pytest.approx(2 / 3, abs=1e-15)  # A at exactly 50 % counts
    assert asr(rates["test"]) == 0.625
    assert mp(rates["test"]) == 0.5
    assert mp(rates["test"], threshold=0.2) == 1.0
    assert asr([0.5, 0.75, 0.0]) == asr(np.array([0.5, 0.75, 0.0])) == asr(torch.tensor([0.5, 0.75, 0.0]))
    train_rows = [r for r in _table() if r.split == "train"]
    assert asr(train_rows) == asr(rates["train"])
    assert math.isnan(asr([])) and math.isnan(mp([]))


def test_inputs_as_tensors_and_split_forms():
    ids = torch.tensor([3, 3, 7, 7, 7])
    succ = torch.tensor([True, False, True, True, False])
    t = episode_success_table(ids, succ)
    assert [(r.object_id, r.split, r.rate) for r in t] == [(3, "all", 0.5), (7, "all", 2 / 3)]
    t2 = episode_success_table(ids, succ, ["tr", "tr", "te", "te", "te"])
    assert [r.split for r in t2] == ["tr", "te"]
    with pytest.raises(KeyError):
        episode_success_table(["A", "Z"], [1, 0], SPLIT)
    with pytest.raises(ValueError):
        episode_success_table(["A", "A"], [1, 0], ["train", "test"])


def test_seed_metrics_and_aggregation():
    m = seed_metrics(_table())
    assert m == {
        "train_asr": pytest.approx(1.25 / 3),
        "train_mp": pytest.approx(2 / 3),
        "train_objects": 3,
        "test_asr": 0.625,
        "test_mp": 0.5,
        "test_objects": 2,
    }
    seeds = [{"train_asr": a, "test_asr": 0.3} for a in (0.4, 0.5, 0.6)]
    agg = aggregate_seeds(seeds)
    assert agg["train_asr"].mean == pytest.approx(0.5)
    assert agg["train_asr"].std == pytest.approx(0.1)  # sample std, ddof=1
    assert agg["test_asr"].std == pytest.approx(0.0, abs=1e-15)
    assert aggregate_seeds(seeds, ddof=0)["train_asr"].std == pytest.approx(math.sqrt(0.02 / 3))
    one = aggregate_seeds(seeds[:1])["train_asr"]
    assert (one.mean, one.n) == (0.4, 1) and math.isnan(one.std)  # one seed: no spread, not a spread of 0
    assert one.format() == "40.0 (n=1)"
    assert agg["train_asr"].format() == "50.0 ± 10.0"


def test_markdown_and_csv_tables(tmp_path):
    results = {
        "open_door": {
            "ours": [{"train_asr": 0.4, "test_asr": 0.2}, {"train_asr": 0.6, "test_asr": 0.4}],
        },
        "pull_drawer": {"ours": [{"train_asr": 0.5, "test_asr": 0.5}]},
    }
    rows = summary_rows(results, metrics=("train_asr", "test_asr"))
    md = format_markdown_table(rows)
    sq = math.sqrt(0.02) * 100  # std of (0.4, 0.6) and of (0.2, 0.4), ddof=1
    assert md == (
        "| task | method | seeds | train_asr | test_asr |\n"
        "| --- | --- | --- | --- | --- |\n"
        f"| open_door | ours | 2 | 50.0 ± {sq:.1f} | 30.0 ± {sq:.1f} |\n"
        "| pull_drawer | ours | 1 | 50.0 (n=1) | 50.0 (n=1) |\n"
    )
    text = write_markdown_table(str(tmp_path / "t.md"), rows, title="ASR (%)")
    assert (tmp_path / "t.md").read_text() == text and text.startswith("## ASR (%)\n\n| task")

    csv_text = write_csv_table(str(tmp_path / "t.csv"), rows)
    lines = csv_text.splitlines()
    assert lines[0] == (
        "task,method,seeds,train_asr_mean,train_asr_std,train_asr_n,test_asr_mean,test_asr_std,test_asr_n"
    )
    values = lines[1].split(",")
    assert values[:3] == ["open_door", "ours", "2"]
    assert float(values[3]) == pytest.approx(0.5) and float(values[4]) == pytest.approx(math.sqrt(0.02))
    assert (tmp_path / "t.csv").read_text() == csv_text

    per_object = object_rows(_table())
    md_obj = format_markdown_table(per_object, columns=["object", "split", "episodes", "rate"])
    assert md_obj.splitlines()[2] == "| A | train | 4 | 50.0 |"
    csv_obj = write_csv_table(str(tmp_path / "o.csv"), per_object)
    assert csv_obj.splitlines()[:2] == ["object,split,episodes,successes,rate", "A,train,4,2,0.5"]


def test_permutation_p_value_exact():
    """Exact two-sided permutation test: 4 vs 4 fully separated seeds -> 2 of C(8, 4) = 70
    relabellings are as extreme; 3 vs 3 cannot go below 2/20; equal groups -> 1; empty -> nan."""
    from warp_afford.metrics import permutation_p_value

    assert permutation_p_value([0.5, 0.6, 0.7, 0.8], [0.0, 0.1, 0.2, 0.3]) == pytest.approx(2 / 70)
    assert permutation_p_value([0.5, 0.6, 0.7], [0.0, 0.1, 0.2]) == pytest.approx(0.1)
    assert permutation_p_value([0.2, 0.2], [0.2, 0.2]) == 1.0
    assert math.isnan(permutation_p_value([], [0.1]))
    # a hand count: a = [1, 0], b = [0, 0]: |diff| 0.5 observed; each of the C(4, 2) = 6 splits puts
    # the 1 in one group of two, so every split has |diff| 0.5 -> p = 1
    assert permutation_p_value([1.0, 0.0], [0.0, 0.0]) == 1.0
    # the random branch agrees with the exact one on a case both can do
    a, b = [0.9, 0.7, 0.8, 0.95, 0.6], [0.1, 0.3, 0.2, 0.65, 0.0]
    exact = permutation_p_value(a, b)
    sampled = permutation_p_value(a, b, max_exact=1, samples=20000, seed=3)
    assert exact == pytest.approx(4 / 252) and sampled == pytest.approx(exact, abs=0.01)


def test_compare_methods_against_the_baseline(tmp_path):
    from warp_afford.metrics import compare_methods, write_csv_table

    results = {
        "pull_drawer": {
            "ours": [{"train_asr": 0.5, "test_asr": 0.4}, {"train_asr": 0.6, "test_asr": 0.5}, {"train_asr": 0.7}],
            "rl": [{"train_asr": 0.0, "test_asr": 0.1}, {"train_asr": 0.1, "test_asr": 0.0}, {"train_asr": 0.2}],
        },
        "open_door": {"ours": [{"train_asr": 0.3}]},  # no baseline: no rows
    }
    rows = compare_methods(results, baseline="rl", metrics=("train_asr", "test_asr"))
    assert [(r["task"], r["method"], r["metric"], r["seeds"]) for r in rows] == [
        ("pull_drawer", "ours", "train_asr", "3 vs 3"), ("pull_drawer", "ours", "test_asr", "2 vs 2")]
    assert rows[0]["difference"] == pytest.approx(0.5) and rows[0]["p_value"] == pytest.approx(0.1)
    assert rows[1]["difference"] == pytest.approx(0.4) and rows[1]["p_value"] == pytest.approx(2 / 6)
    text = write_csv_table(str(tmp_path / "c.csv"), rows)
    assert text.splitlines()[0] == "task,method,baseline,metric,seeds,difference,p_value"
