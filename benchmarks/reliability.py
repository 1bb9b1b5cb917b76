"""Reliability of a noisy fitness: how much of its spread is the policy, how much the seed.

Research statistics of `bench_reliability.py` (imported as ``reliability`` with this folder
on ``sys.path``); not part of the library.

Input: a matrix ``x`` of shape (n policies, k seeds), one trial per cell.

* `icc1`: one-way random-effects ICC(1) (Shrout & Fleiss 1979, case 1): the share of a
  single trial's variance that is between policies, when every trial has its own seed
  (the search as it runs today: each trial draws a fresh seed). ``icc1_k`` is the
  reliability of the mean of k seeds.
* `icc_c1`: two-way ICC(C,1), consistency (Shrout & Fleiss case 3, McGraw & Wong 1996):
  the seed's main effect (a seed that makes every policy better) removed. This is the
  reliability of a ranking in which every policy is scored with the *same* seed (common
  random numbers, ``fitness.crn``): only the policy x seed interaction is noise.
* F-distribution confidence intervals for both (the exact intervals of the normal
  random-effects model, Shrout & Fleiss 1979 Table 3 / McGraw & Wong 1996 Table 7).
* `seed_to_seed_spearman`: mean Spearman correlation between the rankings of two seeds'
  columns (crn), or, ``independent=True``, between two replicates in which each policy
  was given two different seeds at random (averaged over seeded random assignments).
  `bootstrap_ci`: percentile bootstrap over policies (rows resampled with replacement).
* `spearman_brown`: seeds per policy whose mean reaches a wanted reliability.

Every random draw comes from an explicit seed.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import numpy as np

from autosynth import seeding
from autosynth.errors import InputError


def _matrix(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 2 or a.shape[1] < 2:
        raise InputError(f"need an (n policies >= 2, k seeds >= 2) matrix, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError("the fitness matrix holds NaN or infinite values")
    return a


def anova(x) -> dict[str, float]:
    """Mean squares of the one-way (rows) and two-way (rows x columns) ANOVA of ``x``."""
    a = _matrix(x)
    n, k = a.shape
    grand = a.mean()
    rows, cols = a.mean(axis=1), a.mean(axis=0)
    ss_rows = k * float(((rows - grand) ** 2).sum())
    ss_cols = n * float(((cols - grand) ** 2).sum())
    ss_total = float(((a - grand) ** 2).sum())
    ss_within = ss_total - ss_rows
    ss_error = ss_within - ss_cols
    return {"n": n, "k": k, "msr": ss_rows / (n - 1), "msw": ss_within / (n * (k - 1)),
            "msc": ss_cols / (k - 1), "mse": ss_error / ((n - 1) * (k - 1))}


def _f_interval(f0: float, df1: int, df2: int, alpha: float) -> tuple[float, float]:
    from scipy.stats import f as fdist

    fl = f0 / fdist.ppf(1 - alpha / 2, df1, df2)
    fu = f0 * fdist.ppf(1 - alpha / 2, df2, df1)
    return float(fl), float(fu)


def _ratio(num: float, den: float) -> float:
    if den == 0:
        return 1.0 if num == 0 else float(np.sign(num)) * float("inf")
    return num / den


def icc1(x, alpha: float = 0.05) -> dict[str, Any]:
    """One-way random ICC(1) and ICC(1,k), each with its 1-alpha F interval."""
    m = anova(x)
    n, k, msr, msw = m["n"], m["k"], m["msr"], m["msw"]
    if msw == 0:
        return {"icc": 1.0, "ci": [1.0, 1.0], "icc_k": 1.0, "ci_k": [1.0, 1.0], "F": float("inf")}
    f0 = msr / msw
    fl, fu = _f_interval(f0, n - 1, n * (k - 1), alpha)
    return {"icc": (msr - msw) / (msr + (k - 1) * msw), "ci": [(fl - 1) / (fl + k - 1), (fu - 1) / (fu + k - 1)],
            "icc_k": (msr - msw) / msr if msr else float("nan"), "ci_k": [1 - 1 / fl, 1 - 1 / fu], "F": f0}


def icc_c1(x, alpha: float = 0.05) -> dict[str, Any]:
    """Two-way consistency ICC(C,1) (= ICC(3,1)) and ICC(C,k), each with its F interval."""
    m = anova(x)
    n, k, msr, mse = m["n"], m["k"], m["msr"], m["mse"]
    if mse <= 0:
        return {"icc": 1.0, "ci": [1.0, 1.0], "icc_k": 1.0, "ci_k": [1.0, 1.0], "F": float("inf")}
    f0 = msr / mse
    fl, fu = _f_interval(f0, n - 1, (n - 1) * (k - 1), alpha)
    return {"icc": (msr - mse) / (msr + (k - 1) * mse), "ci": [(fl - 1) / (fl + k - 1), (fu - 1) / (fu + k - 1)],
            "icc_k": (msr - mse) / msr if msr else float("nan"), "ci_k": [1 - 1 / fl, 1 - 1 / fu], "F": f0}


def spearman_brown(r: float, target: float = 0.9) -> float:
    """Seeds per policy (real-valued) whose mean has reliability ``target``, from a
    single-trial reliability ``r``: m = target (1 - r) / (r (1 - target))."""
    if not 0 < target < 1:
        raise InputError(f"target reliability must be in (0, 1), got {target}")
    if r <= 0:
        return float("inf")
    if r >= 1:
        return 1.0
    return target * (1 - r) / (r * (1 - target))


def _ranks(a: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    return rankdata(a, axis=0)


def _pearson_cols(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pearson correlation of matching columns of u, v (n, m) -> (m,); NaN where constant."""
    u = u - u.mean(axis=0)
    v = v - v.mean(axis=0)
    den = np.sqrt((u * u).sum(axis=0) * (v * v).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (u * v).sum(axis=0) / np.where(den > 0, den, 1), np.nan)


def spearman(a, b) -> float:
    """Spearman's rho (average ranks for ties) of two vectors."""
    r = _pearson_cols(_ranks(np.asarray(a, float))[:, None], _ranks(np.asarray(b, float))[:, None])
    return float(r[0])


def seed_to_seed_spearman(x, independent: bool = False, assignments: int = 200, seed: int = 0) -> float:
    """Mean Spearman between two seeds' rankings of the policies.

    ``independent=False``: over every pair of columns (every policy scored with the same
    seed in a replicate: common random numbers). ``independent=True``: each of
    ``assignments`` draws gives every policy two different seeds (a random ordered pair
    of columns, ``seeding.rng(seed, "assign")``), as when every trial has its own seed;
    the mean over the draws is returned."""
    a = _matrix(x)
    n, k = a.shape
    if not independent:
        vals = [spearman(a[:, i], a[:, j]) for i, j in itertools.combinations(range(k), 2)]
        return float(np.nanmean(vals))
    rng = seeding.rng(int(seed), "assign")
    first = rng.integers(0, k, size=(n, assignments))
    second = (first + rng.integers(1, k, size=(n, assignments))) % k  # a different column
    rows = np.arange(n)[:, None]
    u, v = a[rows, first], a[rows, second]
    return float(np.nanmean(_pearson_cols(_ranks(u), _ranks(v))))


def bootstrap_ci(x, stat: Callable[[np.ndarray], float], boot: int = 2000, seed: int = 0,
                 alpha: float = 0.05) -> list[float]:
    """Percentile bootstrap interval of ``stat(x)`` over policies: rows of ``x`` resampled
    with replacement (``seeding.rng(seed, "bootstrap")``); resamples where ``stat`` is
    undefined (NaN: every drawn row alike) are dropped."""
    a = _matrix(x)
    rng = seeding.rng(int(seed), "bootstrap")
    vals = []
    for _ in range(int(boot)):
        idx = rng.integers(0, len(a), size=len(a))
        if len(set(idx.tolist())) < 2:
            continue
        v = stat(a[idx])
        if np.isfinite(v):
            vals.append(v)
    if not vals:
        return [float("nan"), float("nan")]
    lo, hi = np.quantile(vals, [alpha / 2, 1 - alpha / 2])
    return [float(lo), float(hi)]


def report(x, boot: int = 2000, seed: int = 0, alpha: float = 0.05) -> dict[str, Any]:
    """Every statistic above for one (policies x seeds) matrix, JSON-ready."""
    a = _matrix(x)
    one, two = icc1(a, alpha), icc_c1(a, alpha)
    ind = dict(independent=True, assignments=50, seed=seed)
    out = {
        "n_policies": int(a.shape[0]), "n_seeds": int(a.shape[1]),
        "between_policy_sd": float(a.mean(axis=1).std(ddof=1)),
        "within_policy_sd": float(np.sqrt(anova(a)["msw"])),
        "interaction_sd": float(np.sqrt(max(anova(a)["mse"], 0.0))),
        "icc1": one["icc"], "icc1_ci": one["ci"], "icc1_k": one["icc_k"], "icc1_k_ci": one["ci_k"],
        "icc_c1": two["icc"], "icc_c1_ci": two["ci"], "icc_ck": two["icc_k"], "icc_ck_ci": two["ci_k"],
        "seeds_for_0.9_independent": spearman_brown(one["icc"]),
        "seeds_for_0.9_crn": spearman_brown(two["icc"]),
        "spearman_crn": seed_to_seed_spearman(a),
        "spearman_crn_ci": bootstrap_ci(a, seed_to_seed_spearman, boot, seed, alpha),
        "spearman_independent": seed_to_seed_spearman(a, independent=True, assignments=400, seed=seed),
        "spearman_independent_ci": bootstrap_ci(a, lambda m: seed_to_seed_spearman(m, **ind), boot, seed, alpha),
    }
    return out
