"""The seeds x instances bootstrap of the experiment scripts (experiments/_common.py)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from autosynth.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))
from _common import seeds_bootstrap  # noqa: E402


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
