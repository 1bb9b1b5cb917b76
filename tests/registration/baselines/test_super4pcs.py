"""Super4PCS: bases, indexed congruent sets against brute force, overlap sweep, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from autosynth.errors import InputError
from autosynth.eval.metrics import pose_errors
from autosynth.registration import get_method
from autosynth.registration.baselines import super4pcs as S4
from autosynth.seeding import rng
from tests.support.cases import make_case, success


def _brute_force_congruent(points, base, eps, angle_tol):
    """4PCS without indexing: every ordered pair of pairs, every test done directly."""
    n = len(points)
    out = set()
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    ang = np.arccos(np.clip(base.cos_angle, -1, 1))
    for i in range(n):
        for j in range(n):
            if i == j or abs(d[i, j] - base.d1) > eps:
                continue
            e1 = points[i] + base.r1 * (points[j] - points[i])
            u1 = (points[j] - points[i]) / d[i, j]
            for k in range(n):
                for l in range(n):  # noqa: E741
                    if k == l or abs(d[k, l] - base.d2) > eps or len({i, j, k, l}) < 4:
                        continue
                    e2 = points[k] + base.r2 * (points[l] - points[k])
                    if np.sum((e1 - e2) ** 2) > eps**2:
                        continue
                    u2 = (points[l] - points[k]) / d[k, l]
                    if abs(np.arccos(np.clip(u1 @ u2, -1, 1)) - ang) <= angle_tol:
                        out.add((i, j, k, l))
    return out


def test_line_invariants_of_a_planted_base():
    b = np.array([[0, 0, 0], [4, 0, 0], [1, -1, 0], [1, 3, 0]], dtype=float)
    base = S4.make_base(b)
    assert base.r1 == pytest.approx(0.25) and base.r2 == pytest.approx(0.25)
    assert base.d1 == pytest.approx(4) and base.d2 == pytest.approx(4) and base.cos_angle == pytest.approx(0)


@pytest.mark.parametrize("n,eps", [(25, 0.05), (35, 0.08), (45, 0.1)])
def test_congruent_sets_match_brute_force(n, eps):
    g = rng(7, "congruent", n)
    pts = g.uniform(-1, 1, size=(n, 3))
    # plant a rigidly moved copy of a base so the answer is never empty
    from scipy.spatial.transform import Rotation

    quad = np.array([[0, 0, 0], [0.8, 0.1, 0], [0.2, -0.4, 0.0], [0.3, 0.5, 0.0]])
    base = S4.make_base(quad)
    R = Rotation.random(random_state=n).as_matrix()
    pts[:4] = quad @ R.T + 0.1
    tol = 0.2
    got = {tuple(q) for q in S4.congruent_sets(pts, base, eps, tol).tolist()}
    want = _brute_force_congruent(pts, base, eps, tol)
    assert got == want
    assert (0, 1, 2, 3) in got


@pytest.mark.parametrize("n,dist,eps", [(2, 0.5, 0.1), (60, 0.3, 0.02), (300, 1.0, 0.05), (800, 0.05, 0.04),
                                        (900, 1.5, 0.01)])
def test_pairs_in_shell_match_all_pairs(n, dist, eps):
    g = rng(8, "shell", n)
    pts = g.uniform(-1, 1, size=(n, 3))
    pts[n // 2 :] = np.round(pts[n // 2 :], 1)  # duplicates and pairs at exactly dist +- eps
    brute = S4.pairs_at_distance(pts, dist, eps, method="brute")
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    want = np.argwhere((np.abs(d - dist) <= eps) & ~np.eye(n, dtype=bool))
    assert np.array_equal(brute, want)
    assert np.array_equal(S4.pairs_in_shell(pts, dist, eps), want)
    assert np.array_equal(S4.pairs_in_shell(pts, dist, eps, cell=eps / 2, chunk=97), want)
    assert np.array_equal(S4.pairs_at_distance(pts, dist, eps, method="grid"), want)


def test_pair_search_is_validated():
    with pytest.raises(InputError, match="pair_search"):
        get_method("super4pcs", pair_search="sphere")
    with pytest.raises(ValueError, match="method"):
        S4.pairs_at_distance(np.zeros((3, 3)), 1.0, 0.1, method="sphere")


def test_select_base_is_coplanar_and_wide():
    case = make_case(0, "full", target_points=500)
    g = rng(8, "base")
    for _ in range(5):
        b = S4.select_base(case.target, 0.9 * case.diameter, 0.02 * case.diameter, g)
        assert b is not None
        _, _, gap = S4.line_invariants(b.points)
        assert gap < 0.02 * case.diameter and 0.1 <= b.r1 <= 0.9 and 0.1 <= b.r2 <= 0.9
        assert min(b.d1, b.d2) > 0.1 * case.diameter
    line = np.c_[np.linspace(0, 1, 50), np.zeros((50, 2))]
    assert S4.select_base(line, 1.0, 0.01, g) is None


def test_num_bases_formula():
    m = get_method("super4pcs", overlap=0.5, success_probability=0.99, min_bases=1, max_bases=1000)
    assert m.num_bases() == int(np.ceil(np.log(0.01) / np.log(1 - 0.5**4)))
    assert get_method("super4pcs", overlap=1.0).num_bases() == 10  # clipped to min_bases


def test_clean_full_pair():
    meth = get_method("super4pcs")
    case = make_case(1, "full")
    res = meth.register(case.source, case.target)
    assert not res.failed, res.info
    assert success(res.pose, case), pose_errors(res.pose, case.T)
    assert res.info["candidates"] > 0 and 0.5 < res.score <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("overlap", [1.0, 0.6])
def test_overlap_sweep_documented_success_rate(overlap):
    # documented: at least 4 of 5 random poses recovered at full overlap and a 60% cut
    meth = get_method("super4pcs")
    ok = 0
    for seed in range(5):
        case = make_case(seed, "full" if overlap == 1.0 else "cut", overlap=overlap)
        res = meth.register(case.source, case.target)
        good = success(res.pose, case)
        ok += good and not res.failed
    assert ok >= 4


def test_deterministic_for_a_seed():
    case = make_case(3, "cut", source_points=1000, target_points=1000)
    a = get_method("super4pcs").register(case.source, case.target)
    b = get_method("super4pcs").register(case.source, case.target)
    # Open3D ICP reduces in parallel: equal up to rounding
    assert np.allclose(a.pose, b.pose, rtol=0, atol=1e-9) and a.failed == b.failed
    assert a.score == pytest.approx(b.score, abs=1e-9)


def test_bad_input():
    meth = get_method("super4pcs")
    case = make_case(0, "full", source_points=300, target_points=300)
    with pytest.raises(InputError, match="at least 4"):
        meth.register(case.source, case.target[:3])
    bad = case.source.copy()
    bad[0, 0] = np.inf
    with pytest.raises(InputError, match="infinite"):
        meth.register(bad, case.target)
    g = rng(9, "planar")
    plane = np.c_[g.uniform(size=(300, 2)), np.zeros(300)]
    res = meth.register(plane, plane)
    assert res.failed and "planar" in res.info["reason"]
    res = meth.register(case.source, g.uniform(-0.05, 0.05, size=(300, 3)))
    assert res.failed
    with pytest.raises(InputError, match="overlap"):
        get_method("super4pcs", overlap=1.5)
    with pytest.raises(InputError, match="unknown super4pcs parameter"):
        get_method("super4pcs", delta=0.1)
