"""Distribution checks for samplers of uniform (Haar) rotations, shared by the tests of
every sampler in the package.

A rotation uniform on SO(3) has its angle a on [0, pi] with density (1 - cos a) / pi
(CDF (a - sin a) / pi) and its axis uniform on the sphere, independent of the angle;
each coordinate of a uniform axis is uniform on [-1, 1] (Archimedes). A sampler uniform
in angle has P(a > 90 deg) = 0.5 instead of 0.82 and is rejected at the sample sizes
used here (chi-square p ~ 1e-220 already for 500 rotations).
"""

from __future__ import annotations

import numpy as np
from scipy import optimize, stats
from scipy.spatial.transform import Rotation


def angles(Rs: np.ndarray) -> np.ndarray:
    """Rotation angles (radians) of (n, 3, 3) matrices."""
    return np.arccos(np.clip((np.trace(Rs, axis1=1, axis2=2) - 1) / 2, -1, 1))


def angle_cdf(a: np.ndarray) -> np.ndarray:
    """CDF of the rotation angle of a uniform rotation, (a - sin a) / pi on [0, pi]."""
    return (a - np.sin(a)) / np.pi


def angle_chi2_pvalue(a: np.ndarray, bins: int = 20) -> float:
    """Chi-square p-value of angles ``a`` (radians) against the uniform-SO(3) angle law,
    on ``bins`` bins of equal probability under that law (every expected count is
    len(a) / bins, so the chi-square approximation holds; equal-width bins would expect
    less than one angle in the first bin)."""
    q = np.linspace(0, 1, bins + 1)[1:-1]
    inner = [optimize.brentq(lambda x, t=t: angle_cdf(x) - t, 0.0, np.pi) for t in q]
    edges = np.concatenate([[0.0], inner, [np.pi]])
    observed = np.histogram(a, bins=edges)[0]
    return float(stats.chisquare(observed, np.full(bins, len(a) / bins)).pvalue)


def axis_ks_pvalues(Rs: np.ndarray) -> list[float]:
    """Kolmogorov-Smirnov p-values of the three axis coordinates against U[-1, 1]."""
    axes = Rotation.from_matrix(Rs).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return [float(stats.kstest(axes[:, c], stats.uniform(-1, 2).cdf).pvalue) for c in range(3)]


def assert_haar(Rs: np.ndarray, alpha: float = 1e-3) -> None:
    """Fail unless the (n, 3, 3) rotations pass the angle-law and uniform-axis tests at
    level ``alpha`` (samples come from fixed seeds, so the outcome is reproducible)."""
    Rs = np.asarray(Rs, dtype=np.float64)
    assert Rs.ndim == 3 and Rs.shape[1:] == (3, 3), Rs.shape
    np.testing.assert_allclose(Rs @ Rs.transpose(0, 2, 1), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-9)
    p = angle_chi2_pvalue(angles(Rs))
    assert p > alpha, f"rotation angles do not follow the uniform-SO(3) law (1 - cos a) / pi: chi-square p = {p:.2e}"
    for c, q in enumerate(axis_ks_pvalues(Rs)):
        assert q > alpha, f"rotation axes are not uniform: KS p = {q:.2e} for coordinate {c}"


def uniform_in_angle(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotations with a uniform axis and an angle uniform on [0, pi]: the wrong
    sampler `assert_haar` must reject (the tests check that it does)."""
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return Rotation.from_rotvec(axis * rng.uniform(0, np.pi, (n, 1))).as_matrix()
