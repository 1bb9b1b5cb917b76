"""benchmarks/reliability.py against published values and naive re-implementations."""

import itertools
import sys

import numpy as np
import pytest
from scipy.stats import spearmanr

from autosynth.errors import InputError
from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
import reliability as rel  # noqa: E402

#: Shrout & Fleiss (1979) Table 2: 6 targets x 4 judges
SF = [[9, 2, 5, 8], [6, 1, 3, 2], [8, 4, 6, 8], [7, 1, 2, 6], [10, 5, 6, 9], [6, 2, 4, 7]]


def test_icc_matches_shrout_fleiss_table_and_psych_intervals():
    # Shrout & Fleiss 1979 give ICC(1,1) = .17, ICC(3,1) = .71, ICC(1,4) = .44, ICC(3,4) = .91;
    # the F intervals are those R's psych::ICC prints for this data
    one, three = rel.icc1(SF), rel.icc_c1(SF)
    assert one["icc"] == pytest.approx(0.1657, abs=5e-4) and one["icc_k"] == pytest.approx(0.4428, abs=5e-4)
    assert three["icc"] == pytest.approx(0.7148, abs=5e-4) and three["icc_k"] == pytest.approx(0.9093, abs=5e-4)
    assert one["F"] == pytest.approx(1.79, abs=0.01) and three["F"] == pytest.approx(11.03, abs=0.01)
    assert one["ci"] == pytest.approx([-0.133, 0.723], abs=1e-3)
    assert one["ci_k"] == pytest.approx([-0.884, 0.912], abs=1e-3)
    assert three["ci"] == pytest.approx([0.342, 0.946], abs=1e-3)
    assert three["ci_k"] == pytest.approx([0.676, 0.986], abs=1e-3)


def _naive_icc(x):
    """Textbook sums of squares with explicit loops."""
    n, k = len(x), len(x[0])
    g = sum(sum(r) for r in x) / (n * k)
    rm = [sum(r) / k for r in x]
    cm = [sum(x[i][j] for i in range(n)) / n for j in range(k)]
    msr = k * sum((m - g) ** 2 for m in rm) / (n - 1)
    msw = sum((x[i][j] - rm[i]) ** 2 for i in range(n) for j in range(k)) / (n * (k - 1))
    mse = sum((x[i][j] - rm[i] - cm[j] + g) ** 2 for i in range(n) for j in range(k)) / ((n - 1) * (k - 1))
    return (msr - msw) / (msr + (k - 1) * msw), (msr - mse) / (msr + (k - 1) * mse)


def test_icc_equals_a_naive_implementation_on_random_data():
    rng = np.random.default_rng(3)
    for n, k in [(5, 2), (12, 3), (7, 6)]:
        x = rng.normal(size=(n, 1)) + 0.7 * rng.normal(size=(n, k)) + rng.normal(size=(1, k))
        a, c = _naive_icc(x.tolist())
        assert rel.icc1(x)["icc"] == pytest.approx(a, rel=1e-12)
        assert rel.icc_c1(x)["icc"] == pytest.approx(c, rel=1e-12)
        lo, hi = rel.icc1(x)["ci"]
        assert lo < rel.icc1(x)["icc"] < hi


def test_a_seed_shift_is_noise_for_icc1_but_not_for_the_consistency_icc():
    """x = policy + seed offset: with common random numbers the ranking is perfect."""
    x = np.array([1.0, 2.0, 3.5, 4.0, 6.0])[:, None] + np.array([0.0, 3.0, -2.0])[None, :]
    assert rel.icc_c1(x)["icc"] == pytest.approx(1.0) and rel.seed_to_seed_spearman(x) == pytest.approx(1.0)
    assert rel.icc1(x)["icc"] < 0.6
    assert rel.seed_to_seed_spearman(x, independent=True, assignments=300) < 0.9


def test_spearman_equals_scipy_with_ties():
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 4, 15).astype(float), rng.normal(size=15)
    assert rel.spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, rel=1e-12)


def test_seed_to_seed_spearman_crn_is_the_mean_over_column_pairs():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(8, 4))
    want = np.mean([spearmanr(x[:, i], x[:, j]).statistic for i, j in itertools.combinations(range(4), 2)])
    assert rel.seed_to_seed_spearman(x) == pytest.approx(want, rel=1e-12)


def test_independent_spearman_approaches_the_exact_mean_over_assignments():
    """k = 2: each policy's pair is (0, 1) or (1, 0); enumerate all 2^n assignments."""
    rng = np.random.default_rng(2)
    x = rng.normal(size=(5, 1)) + 0.8 * rng.normal(size=(5, 2))
    exact = np.mean([spearmanr([x[i, s] for i, s in enumerate(f)], [x[i, 1 - s] for i, s in enumerate(f)]).statistic
                     for f in itertools.product([0, 1], repeat=5)])
    got = rel.seed_to_seed_spearman(x, independent=True, assignments=20000, seed=4)
    assert got == pytest.approx(exact, abs=0.02)
    assert got == rel.seed_to_seed_spearman(x, independent=True, assignments=20000, seed=4)  # seeded


def test_bootstrap_interval_is_seeded_and_brackets_a_strong_signal():
    rng = np.random.default_rng(5)
    x = np.arange(12.0)[:, None] + 0.3 * rng.normal(size=(12, 3))
    ci = rel.bootstrap_ci(x, rel.seed_to_seed_spearman, boot=300, seed=1)
    assert ci == rel.bootstrap_ci(x, rel.seed_to_seed_spearman, boot=300, seed=1)
    assert 0.8 < ci[0] <= rel.seed_to_seed_spearman(x) <= ci[1] <= 1.0


def test_spearman_brown_and_report():
    assert rel.spearman_brown(0.5, 0.9) == pytest.approx(9.0)
    assert rel.spearman_brown(0.9, 0.9) == pytest.approx(1.0)
    r = rel.report(SF, boot=200)
    assert r["icc1"] == pytest.approx(rel.icc1(SF)["icc"]) and r["n_policies"] == 6 and r["n_seeds"] == 4
    assert r["seeds_for_0.9_crn"] == pytest.approx(rel.spearman_brown(r["icc_c1"]))


def test_bad_matrices_are_refused():
    with pytest.raises(InputError):
        rel.icc1([[1.0, 2.0]])
    with pytest.raises(InputError):
        rel.icc_c1([[1.0, float("nan")], [2.0, 3.0]])
