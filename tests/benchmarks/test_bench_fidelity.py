"""The statistics and stage bookkeeping of benchmarks/bench_fidelity.py."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from scipy.stats import kendalltau, spearmanr

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_fidelity as bf  # noqa: E402


def test_vectorised_rank_correlations_match_scipy_with_ties():
    g = np.random.default_rng(0)
    a = g.normal(size=(40, 9))
    b = a + g.normal(size=(40, 9))
    a[:, 1] = a[:, 2]  # ties, as bootstrap resamples make them
    b[:, 3] = b[:, 5]
    np.testing.assert_allclose(bf._spearman_rows(a, b), [spearmanr(x, y).statistic for x, y in zip(a, b)])
    np.testing.assert_allclose(bf._kendall_rows(a, b), [kendalltau(x, y).statistic for x, y in zip(a, b)])


def test_bootstrap_interval_brackets_the_estimate_and_narrows_with_agreement():
    g = np.random.default_rng(1)
    x = g.normal(size=12)
    close = bf.correlation(x, x + 0.05 * g.normal(size=12), seed=0)
    far = bf.correlation(x, g.normal(size=12), seed=0)
    for c in (close, far):
        assert c["spearman_ci"][0] <= c["spearman"] <= c["spearman_ci"][1]
        assert c["kendall_ci"][0] <= c["kendall"] <= c["kendall_ci"][1]
    assert close["spearman_ci"][0] > 0.8 > far["spearman_ci"][1] - 1.0
    assert np.ptp(close["spearman_ci"]) < np.ptp(far["spearman_ci"])


def test_merge_stages_joins_contiguous_stages_and_accumulates_seconds():
    base = {"arm": "main", "policy": "p", "labels": "0,0,0,0,0,0,0,0,0,0,0", "seed": 0, "sets": [],
            "threads": 1, "num_params": 1, "iters_per_s": 1.0, "load_average": [0, 0, 0]}
    s1 = {**base, "start": 0, "end": 10, "fitness_at": {"5": 3.0, "10": 2.0}, "seconds_at": {"5": 1.0, "10": 2.0},
          "seconds": 2.0}
    s2 = {**base, "start": 10, "end": 20, "fitness_at": {"20": 1.0}, "seconds_at": {"20": 1.5}, "seconds": 1.5}
    gap = {**base, "start": 30, "end": 40, "fitness_at": {"40": 0.5}, "seconds_at": {"40": 1.0}, "seconds": 1.0}
    (m,) = bf.merge_stages([s2, gap, s1])
    assert m["fitness_at"] == {"5": 3.0, "10": 2.0, "20": 1.0} and m["iterations"] == 20
    assert m["seconds_at"]["20"] == pytest.approx(3.5)
    assert bf.merge_stages([s2]) == []  # no first stage: nothing to report


def test_choose_budget_takes_the_cheapest_agreeing_budget():
    pairs = {"250-1000": {"spearman": 0.5}, "500-1000": {"spearman": 0.85}}
    s = {"budgets_reported": [250, 500, 1000], "between_budgets": pairs, "per_seed": {}}
    assert bf.choose_budget(s)["budget"] == 500
    pairs["500-1000"]["spearman"] = 0.7
    assert bf.choose_budget(s)["budget"] == 1000  # none agrees: the largest itself
