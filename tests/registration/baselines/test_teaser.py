"""TEASER++: each stage against a naive reference, the outlier sweep, bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autosynth.errors import InputError
from autosynth.eval.metrics import pose_errors
from autosynth.geometry.rotations import rotation_error_deg
from autosynth.registration import get_method
from autosynth.registration.baselines import features as F
from autosynth.registration.baselines import teaser as TE
from autosynth.seeding import rng
from tests.support.cases import make_case, make_correspondences, success


# ------------------------------------------------------------------ naive references
def _exhaustive_clique_size(n: int, edges: np.ndarray) -> int:
    adj = np.zeros((n, n), dtype=bool)
    adj[edges[:, 0], edges[:, 1]] = adj[edges[:, 1], edges[:, 0]] = True
    best = 1 if n else 0
    for mask in range(1, 1 << n):
        vs = [i for i in range(n) if mask >> i & 1]
        if len(vs) > best and all(adj[a, b] for a, b in itertools.combinations(vs, 2)):
            best = len(vs)
    return best


@pytest.mark.parametrize("n,density", [(6, 0.5), (10, 0.3), (12, 0.6), (13, 0.8), (14, 0.5)])
def test_max_clique_matches_exhaustive_search(n, density):
    g = rng(1, "clique", n)
    for _rep in range(3):
        i, j = np.triu_indices(n, k=1)
        keep = g.random(len(i)) < density
        edges = np.stack([i[keep], j[keep]], axis=1)
        c = TE.max_clique(n, edges)
        adj = {(a, b) for a, b in edges.tolist()} | {(b, a) for a, b in edges.tolist()}
        assert all((a, b) in adj for a, b in itertools.combinations(c.tolist(), 2)), "not a clique"
        assert len(c) == _exhaustive_clique_size(n, edges)


@pytest.mark.parametrize("n,density", [(40, 0.5), (80, 0.3), (60, 0.85)])
def test_max_clique_matches_igraph_on_larger_graphs(n, density):
    import igraph as ig

    g = rng(2, "clique-ig", n)
    i, j = np.triu_indices(n, k=1)
    keep = g.random(len(i)) < density
    plant = g.choice(n, n // 4, replace=False)  # a planted clique makes the answer non-trivial
    keep |= np.isin(i, plant) & np.isin(j, plant)
    edges = np.stack([i[keep], j[keep]], axis=1)
    c, exact = TE.max_clique_search(n, edges)
    assert exact
    assert len(c) == ig.Graph(n=n, edges=edges.tolist()).clique_number()
    adj = {(a, b) for a, b in edges.tolist()}
    assert all((a, b) in adj for a, b in itertools.combinations(c.tolist(), 2))


def test_max_clique_budget_returns_a_clique_and_says_so():
    g = rng(3, "clique-budget")
    n = 120
    i, j = np.triu_indices(n, k=1)
    keep = g.random(len(i)) < 0.9
    edges = np.stack([i[keep], j[keep]], axis=1)
    c, exact = TE.max_clique_search(n, edges, budget=5)
    adj = {(a, b) for a, b in edges.tolist()}
    assert all((a, b) in adj for a, b in itertools.combinations(c.tolist(), 2)) and len(c) >= 2
    assert exact is False


def test_consistency_edges_match_loop():
    g = rng(2, "edges")
    a = g.normal(size=(30, 3))
    b = a + g.normal(scale=0.05, size=a.shape)
    got = {tuple(e) for e in TE.consistency_edges(a, b, 0.05).tolist()}
    want = {(i, j) for i in range(30) for j in range(i + 1, 30)
            if abs(np.linalg.norm(b[j] - b[i]) - np.linalg.norm(a[j] - a[i])) <= 0.1}
    assert got == want and 0 < len(got) < 435


def _brute_force_tls_rotation(a, b, bound):
    """Global TLS optimum: the optimal inlier set's least-squares rotation (all subsets)."""
    best = (np.inf, None)
    n = len(a)
    for k in range(2, n + 1):
        for sub in itertools.combinations(range(n), k):
            s = list(sub)
            R = F.rotation_from_cross_covariance(a[s].T @ b[s])
            c = TE.tls_cost(R, a, b, bound)
            if c < best[0]:
                best = (c, R)
    return best


@pytest.mark.parametrize("n,n_out", [(6, 1), (8, 2), (9, 4), (10, 3)])
def test_gnc_tls_rotation_matches_brute_force(n, n_out):
    g = rng(3, "gnc", n, n_out)
    for _rep in range(4):
        R = Rotation.random(random_state=int(g.integers(1 << 30))).as_matrix()
        a = g.normal(size=(n, 3))
        b = a @ R.T + g.normal(scale=0.01, size=(n, 3))
        b[:n_out] = g.normal(size=(n_out, 3)) * 2
        bound = 0.05
        res = TE.gnc_tls_rotation(a, b, bound)
        cost_bf, R_bf = _brute_force_tls_rotation(a, b, bound)
        assert res.cost == pytest.approx(cost_bf, rel=1e-6, abs=1e-9)
        assert float(rotation_error_deg(res.R.T @ R_bf, np.eye(3))) < 0.1
        assert res.inliers[n_out:].all()


@pytest.mark.parametrize("n", [1, 2, 5, 20, 60])
def test_adaptive_voting_is_the_exact_1d_tls_optimum(n):
    g = rng(4, "vote", n)
    v = np.concatenate([g.normal(0.3, 0.01, size=max(1, n // 2)), g.uniform(-2, 2, size=n - max(1, n // 2))])
    bound = 0.05
    x, inl = TE.adaptive_voting(v, bound)
    grid = np.linspace(v.min() - 0.1, v.max() + 0.1, 200001)
    cost = lambda x: np.minimum((x - v[:, None]) ** 2, bound**2).sum(axis=0)  # noqa: E731
    assert cost(np.array([x]))[0] <= cost(grid).min() + 1e-9
    assert (inl == (np.abs(v - x) <= bound)).all()


# ------------------------------------------------------------------ correspondence-level sweep
@pytest.mark.parametrize("outlier_ratio", [0.0, 0.5, 0.9])
def test_outlier_sweep_documented_success_rate(outlier_ratio):
    # documented: 8/8 poses recovered at 0, 50 and 90% outliers (100 correspondences,
    # noise 0.5% of the diameter, noise bound 1%)
    ok = 0
    for seed in range(8):
        a, b, T, d = make_correspondences(seed, 100, outlier_ratio, 0.005)
        R, t = T[:3, :3], T[:3, 3]
        sol = TE.solve_correspondences(a, b, 0.01 * d)
        rot = float(rotation_error_deg(sol.T[:3, :3].T @ R, np.eye(3)))
        ok += rot < 2.0 and np.linalg.norm(sol.T[:3, 3] - t) < 0.01 * d
        true = set(range(int(round(outlier_ratio * 100)), 100))
        assert len(set(sol.inliers.tolist()) - true) <= 1  # at most one lucky outlier kept
        assert len(set(sol.inliers.tolist()) & true) >= 0.8 * len(true)
    assert ok == 8


def test_source_nearest_matches_loop():
    g = rng(6, "s2t")
    a, b = g.normal(size=(25, 4)), g.normal(size=(17, 4))
    got = F.source_nearest(a, b)
    want = [(i, int(np.argmin(np.linalg.norm(b - a[i], axis=1)))) for i in range(25)]
    assert got.tolist() == [list(w) for w in want]


def _mirror_case(seed):
    """Correspondences on the ape: 12 true ones, a mirror-image matching of 40 (consistent
    in every pairwise distance, explained by no rotation) and 60 random outliers."""
    g = rng(seed, "mirror")
    pts = make_case(seed, "full").source
    d = F.diameter(pts)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(g.integers(1 << 30))).as_matrix()
    T[:3, 3] = g.uniform(-0.1, 0.1, 3)
    M = np.eye(4)
    M[:3, :3] = T[:3, :3] @ np.diag([-1.0, 1.0, 1.0])  # a reflection, then the pose
    M[:3, 3] = T[:3, 3]
    idx = g.choice(len(pts), 112, replace=False)
    a = pts[idx]
    b = np.empty_like(a)
    b[:12] = F.transform(a[:12], T)
    b[12:52] = F.transform(a[12:52], M)
    b[52:] = T[:3, 3] + g.uniform(-d / 2, d / 2, size=(60, 3))
    b += g.normal(scale=0.002 * d, size=b.shape)
    return a, b, T, d


def test_mirror_clique_is_rejected_and_the_rigid_one_found():
    # Pairwise distances cannot tell a reflection from a rotation: the maximum clique is
    # the 40 mirrored matches, which plain TEASER++ (max_cliques=1) then cannot fit.
    # Found on the LM-O ape, whose FPFH matches include such a mirror set.
    for seed in range(3):
        a, b, T, d = _mirror_case(seed)
        plain = TE.solve_correspondences(a, b, 0.01 * d, max_cliques=1)
        assert set(plain.clique.tolist()) >= set(range(12, 52)), "the mirror set is the maximum clique"
        assert pose_errors(plain.T, T)[0] > 10
        sol = TE.solve_correspondences(a, b, 0.01 * d, max_cliques=8)
        r, t = pose_errors(sol.T, T)
        assert r < 2.0 and t < 0.01 * d, (seed, r, t)
        assert len(set(sol.inliers.tolist()) & set(range(12))) >= 10 and sol.round > 1
        assert len(sol.candidates) == sol.searches >= 2


# ------------------------------------------------------------------ whole method
def test_clean_pair_from_clouds_fpfh():
    # mutual matches: on full-overlap pairs the default (every source point's match) gives
    # a dense graph whose clique search takes tens of seconds (docs/baselines.md)
    meth = get_method("teaser", mutual=True)
    for seed in range(2):
        case = make_case(seed, "full")
        res = meth.register(case.source, case.target)
        assert not res.failed, res.info
        assert success(res.pose, case), pose_errors(res.pose, case.T)
        assert set(res.timings) >= {"features", "match", "solve"}


def test_plain_teaser_without_icp_is_close():
    case = make_case(0, "full")
    res = get_method("teaser", icp=False, mutual=True, max_cliques=1, spacing_floor=2.5).register(case.source, case.target)
    r, t = pose_errors(res.pose, case.T)
    assert not res.failed and r < 3.0 and t < 0.02 * case.diameter


def test_deterministic_for_a_seed():
    case = make_case(3, "cut", source_points=1000, target_points=1000)
    a = get_method("teaser").register(case.source, case.target)
    b = get_method("teaser").register(case.source, case.target)
    # Open3D ICP reduces in parallel: equal up to rounding
    assert np.allclose(a.pose, b.pose, rtol=0, atol=1e-9) and a.failed == b.failed
    assert a.score == pytest.approx(b.score, abs=1e-9)


def test_bad_input():
    meth = get_method("teaser")
    good = make_case(0, "full", source_points=300, target_points=300)
    bad = good.target.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        meth.register(good.source, bad)
    with pytest.raises(InputError, match="at least 3"):
        meth.register(good.source[:2], good.target)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        meth.register(good.source[:, :2], good.target)
    g = rng(5, "planar")
    plane = np.c_[g.uniform(size=(500, 2)), np.zeros(500)]
    res = meth.register(plane, plane + 0.1)
    assert res.failed and "planar" in res.info["reason"]
    line = np.c_[np.linspace(0, 1, 100), np.zeros((100, 2))]
    assert meth.register(line, line).failed
    # unrelated random clouds: no trustworthy pose
    res = meth.register(good.source, g.uniform(-0.05, 0.05, size=(300, 3)))
    assert res.failed


def test_factory_validates_parameters():
    with pytest.raises(InputError, match="unknown teaser parameter"):
        get_method("teaser", noise=0.1)
    with pytest.raises(InputError, match="noise_ratio"):
        get_method("teaser", noise_ratio=-1)
    m = get_method("teaser", noise_ratio=0.02, diameter=0.1)
    assert m.name == "teaser" and m.noise_ratio == 0.02
    with pytest.raises(InputError, match="max_cliques"):
        get_method("teaser", max_cliques=0)
    with pytest.raises(InputError, match="rigid_fraction"):
        get_method("teaser", rigid_fraction=1.5)


@pytest.mark.slow
def test_depth_views_as_ransac():
    # on camera depth views of the ape plain TEASER++ with mutual matches
    # recovered 4/10 where RANSAC on the same FPFH recovered 10/10; with RANSAC's
    # putative set, its voxel and the mirror-clique rejection: 9/10 (10 views, bench_global)
    ok = 0
    for seed in (0, 1, 2, 3):  # plain TEASER++ failed on all four
        case = make_case(seed, "render")
        res = get_method("teaser").register(case.source, case.target)
        ok += success(res.pose, case) and not res.failed
    assert ok >= 3
