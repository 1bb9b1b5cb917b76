"""The seeds x instances bootstrap of the experiment scripts (experiments/_common.py)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from autosynth.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))
from _common import seeds_bootstrap, spearman_bootstrap  # noqa: E402


def test_one_seed_interval_matches_the_normal_approximation():
    """One seed, 400 Bernoulli(0.5) instances with exactly half ones: the percentile interval
    of the mean is about mean +- 1.96 * sqrt(0.25 / 400) = 0.5 +- 0.049."""
    x = np.tile([0.0, 1.0], 200)[None]
    r = seeds_bootstrap({"a": x}, n=4000, seed=1)
    lo, hi = r["cells"]["a"]["ci"]
    assert r["cells"]["a"]["mean"] == 0.5
    assert 0.5 - lo == pytest.approx(0.049, abs=0.006) and hi - 0.5 == pytest.approx(0.049, abs=0.006)


def test_seed_spread_widens_the_interval_and_differences_are_paired():
    rng = np.random.default_rng(0)
    base = rng.random((1, 300))
    same = np.repeat(base, 3, axis=0)
    spread = same + np.array([[-0.1], [0.0], [0.1]])  # seeds differ by a constant each
    r = seeds_bootstrap({"same": same, "spread": spread, "up": same + 0.05}, reference="up", n=2000)
    w = {k: np.diff(c["ci"])[0] for k, c in r["cells"].items()}
    assert w["spread"] > 2 * w["same"]
    assert r["cells"]["spread"]["per_seed"] == pytest.approx(list(base.mean() + np.array([-0.1, 0.0, 0.1])))
    # paired over instances: up - same is 0.05 in every draw
    d = r["differences"]["same"]
    assert d["mean"] == pytest.approx(0.05) and d["ci"] == pytest.approx([0.05, 0.05]) and d["p_not_better"] == 0.0
    assert r["differences"]["spread"]["ci"][0] < 0.05 < r["differences"]["spread"]["ci"][1]


def test_same_seed_gives_the_same_intervals_and_bad_shapes_are_refused():
    x = np.random.default_rng(3).random((2, 50))
    assert seeds_bootstrap({"a": x}, seed=5, n=500) == seeds_bootstrap({"a": x}, seed=5, n=500)
    with pytest.raises(ValueError, match="same instances"):
        seeds_bootstrap({"a": x, "b": x[:, :40]})


def test_spearman_bootstrap_of_well_separated_sets_is_minus_one():
    """Set means 0.2 / 0.4 / 0.6 / 0.8 with instance noise far below their spacing: every draw
    keeps the order, so rho = -1 against an increasing x in every draw (p = 0)."""
    rng = np.random.default_rng(0)
    cells = [m + 0.01 * rng.standard_normal((2, 200)) for m in (0.2, 0.4, 0.6, 0.8)]
    r = spearman_bootstrap([1.0, 2.0, 3.0, 4.0], cells, n=500)
    assert r["rho"] == 1.0 and r["ci"] == [1.0, 1.0] and r["p_not_negative"] == 1.0
    r = spearman_bootstrap([4.0, 3.0, 2.0, 1.0], cells, n=500)
    assert r["rho"] == -1.0 and r["ci"] == [-1.0, -1.0] and r["p_not_negative"] == 0.0
    assert r["sets"] == 4 and r["instances"] == 200 and r["undefined_draws"] == 0


def test_spearman_bootstrap_of_indistinguishable_sets_straddles_zero():
    """Four sets drawn from the same Bernoulli(0.5): the interval covers 0 and p is far from 0."""
    rng = np.random.default_rng(3)
    cells = [(rng.random((3, 150)) < 0.5).astype(float) for _ in range(4)]
    r = spearman_bootstrap([1.0, 2.0, 3.0, 4.0], cells, n=1000, seed=2)
    assert r["ci"][0] < 0 < r["ci"][1] and 0.1 < r["p_not_negative"] < 0.9


def test_spearman_bootstrap_counts_draws_with_equal_means_as_undefined():
    same = np.ones((1, 10))
    r = spearman_bootstrap([1.0, 2.0, 3.0], [same, same, same], n=50)
    assert r["undefined_draws"] == 50 and r["p_not_negative"] == 1.0
    assert np.isnan(r["rho"]) and np.isnan(r["ci"]).all()


def test_spearman_bootstrap_refuses_mismatched_cells():
    with pytest.raises(ValueError, match="one cell per x value"):
        spearman_bootstrap([1.0, 2.0], [np.ones((1, 5))] * 2)
    with pytest.raises(ValueError, match="same instances"):
        spearman_bootstrap([1.0, 2.0, 3.0], [np.ones((1, 5)), np.ones((1, 5)), np.ones((1, 6))])


def test_spearman_permutation_p_is_exact():
    from _common import spearman_permutation_p

    x = [1, 2, 3, 4, 5, 6]
    assert spearman_permutation_p(x, [6, 5, 4, 3, 2, 1]) == pytest.approx(1 / 720)  # only itself
    assert spearman_permutation_p(x, [1, 2, 3, 4, 5, 6]) == 1.0  # every ordering has rho <= +1
    # rho = -0.6 (sum d^2 = 56): count the orderings at or below it by brute force
    import itertools

    from scipy.stats import spearmanr

    y = [5, 6, 4, 2, 3, 1]
    obs = spearmanr(x, y).statistic
    want = np.mean([spearmanr(x, p).statistic <= obs + 1e-12 for p in itertools.permutations(y)])
    assert spearman_permutation_p(x, y) == pytest.approx(want)
    assert spearman_permutation_p([1, 2, 3], [3, 2, 1]) == pytest.approx(1 / 6)  # only itself of 3!
    with pytest.raises(ValueError):
        spearman_permutation_p([1, 2], [2, 1])


def test_spearman_permutation_p_samples_orderings_beyond_nine_values():
    from _common import spearman_permutation_p

    x = list(range(12))
    # only the reversed order (1 of 12!) reaches rho = -1: no random ordering does
    assert spearman_permutation_p(x, x[::-1], draws=500) == pytest.approx(1 / 501)
    assert spearman_permutation_p(x, x, draws=500) == 1.0
    # no relation: about half the orderings fall at or below a rho near 0
    y = [3, 9, 0, 7, 5, 11, 1, 6, 10, 2, 8, 4]
    assert 0.2 < spearman_permutation_p(x, y, draws=2000) < 0.8
    assert spearman_permutation_p(x, y, draws=300, seed=1) == spearman_permutation_p(x, y, draws=300, seed=1)
    # 11 sets, a perfect inverse order: the sampled p is its floor 1 / (draws + 1)
    x = list(range(11))
    assert spearman_permutation_p(x, x[::-1], draws=2000) == pytest.approx(1 / 2001)
    assert spearman_permutation_p(x, x, draws=2000) == pytest.approx(1.0)
