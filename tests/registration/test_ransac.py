"""Correspondence RANSAC of the learned pose heads: the vectorised search equals its loop
reference, recovers poses through outliers, and gives the same pose for any thread count."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from autosynth.registration import ransac


def _case(n, outliers, seed, noise=0.002):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, size=(n, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(0, 0.5, 3)
    tgt = src @ R.T + t + rng.normal(0, noise, size=src.shape)
    bad = rng.permutation(n)[: int(outliers * n)]
    tgt[bad] = rng.uniform(-2, 2, size=(len(bad), 3))
    return src, tgt, R, t


@pytest.mark.parametrize("n,outliers,iterations,sub", [(5, 0.0, 40, False), (12, 0.4, 700, False), (60, 0.7, 1500, True),
                                                        (200, 0.5, 600, True)])
def test_vectorised_search_equals_the_loop_reference(n, outliers, iterations, sub):
    src, tgt, _, _ = _case(n, outliers, seed=n)
    keep = np.random.default_rng(n).permutation(n)[: max(3, n // 2)] if sub else None
    fast = ransac.ransac_rigid(src, tgt, 0.05, iterations, np.random.default_rng(11), keep=keep)
    slow = ransac.ransac_rigid_naive(src, tgt, 0.05, iterations, np.random.default_rng(11), keep=keep)
    assert fast.inliers == slow.inliers and fast.hypotheses == slow.hypotheses
    np.testing.assert_allclose(fast.pose, slow.pose, atol=1e-12)


@pytest.mark.parametrize("need", [0, 40, 100, 149])
def test_bounded_overlap_abandons_only_rows_that_cannot_reach_the_bound(need):
    """`nearest_sq_dist_bounded` fills every row that keeps ``need`` points within reach
    bitwise as `nearest_sq_dist` does, and abandons only rows whose full count is below
    ``need``; `_overlap` gives those count -1 and the others the full search's count and sum."""
    from autosynth.nn.compiled.search import nearest_sq_dist, nearest_sq_dist_bounded

    rng = np.random.default_rng(need)
    T = rng.normal(size=(192, 3))
    X = np.concatenate([T[None, :150] + rng.normal(scale=s, size=(1, 150, 3)) for s in
                        np.linspace(0.0, 0.6, 30)])  # from every point within reach to few
    X = np.concatenate([X, rng.normal(size=(10, 150, 3))])
    d2 = 0.05
    full = np.empty(X.shape[:2])
    nearest_sq_dist(X, T, full)
    out, alive = np.empty(X.shape[:2]), np.empty(len(X), dtype=bool)
    nearest_sq_dist_bounded(X, T, d2, need, out, alive)
    counts = (full < d2).sum(1)
    np.testing.assert_array_equal(alive, counts >= need)
    np.testing.assert_array_equal(out[alive], full[alive])
    cnt, sse = ransac._overlap(X, T, d2, need)
    np.testing.assert_array_equal(cnt, np.where(counts >= need, counts, -1))
    np.testing.assert_array_equal(sse[alive], np.where(full < d2, full, 0).sum(1)[alive])
    assert 0 < alive.sum() < len(X) or need == 0


def test_edge_length_prefilter_keeps_every_sample_the_fit_accepts():
    """`_rigid_possible` may drop only samples that fail the check after the Kabsch fit: over
    20000 samples of a case with 80% wrong correspondences (and samples placed right at the
    bound), every sample the fit accepts is kept, and most rejected ones are dropped."""
    from autosynth.registration.baselines.features import kabsch

    src, tgt, _, _ = _case(300, 0.8, seed=5, noise=0.02)
    idx = ransac.draw_triples(np.random.default_rng(0), len(src), 20000)
    d = 0.05
    T = kabsch(src[idx], tgt[idx])
    res = ((np.einsum("hij,hkj->hki", T[:, :3, :3], src[idx]) + T[:, None, :3, 3] - tgt[idx]) ** 2).sum(-1)
    accepted = (res < d * d).all(axis=1)
    kept = ransac._rigid_possible(src[idx], tgt[idx], d)
    assert accepted.sum() > 50
    assert not (accepted & ~kept).any()
    assert (~kept).sum() > 0.8 * (~accepted).sum()
    # three points whose partners sit just inside the distance: the fit passes and the filter keeps them
    a = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    b = a + np.array([[-1, 0, 0], [1, 0, 0], [0, 0, 0]]) * (d * (1 - 1e-12))
    assert ransac._rigid_possible(a[None], b[None], d).all()


def test_search_with_the_prefilter_equals_the_full_search_bitwise():
    """Dropping samples no fit could accept leaves the pose, inlier and hypothesis counts of
    the search that fits every sample (the function as it was before the filter), bitwise."""
    from autosynth.registration.baselines.features import kabsch

    def full(src, tgt, distance, iterations, rng):
        a, b = np.asarray(src, float), np.asarray(tgt, float)
        d2, best, need, drawn = distance**2, (-1, np.inf, None), np.inf, 0
        while drawn < iterations:
            n = min(ransac.CHUNK, iterations - drawn)
            idx = ransac.draw_triples(rng, len(a), n)
            drawn += n
            T = kabsch(a[idx], b[idx])
            R, t = T[:, :3, :3], T[:, :3, 3]
            res = ((np.einsum("hij,hkj->hki", R, a[idx]) + t[:, None] - b[idx]) ** 2).sum(-1)
            valid = np.flatnonzero((res < d2).all(axis=1))
            if len(valid):
                cnt, sse = ransac._overlap(np.einsum("hij,pj->hpi", R[valid], a) + t[valid][:, None], b, d2)
                rmse = np.sqrt(sse / np.maximum(cnt, 1))
                top = int(cnt.max())
                if top > best[0] or (top == best[0] and rmse[cnt == top].min() < best[1]):
                    cand = np.flatnonzero(cnt == top)
                    h = cand[np.argmin(rmse[cand])]
                    best = (top, float(rmse[h]), T[valid[h]])
                    need = ransac._needed(ransac._corres_ratio(a, b, np.arange(len(a)), best[2], d2), 0.999)
            if drawn >= need:
                break
        return best[2], best[0], drawn

    for seed, outliers in ((1, 0.5), (2, 0.9), (3, 0.97)):
        src, tgt, _, _ = _case(192, outliers, seed=seed, noise=0.01)
        pose, inliers, drawn = full(src, tgt, 0.05, 20000, np.random.default_rng(seed))
        res = ransac.ransac_rigid(src, tgt, 0.05, 20000, np.random.default_rng(seed))
        assert res.inliers == inliers and res.hypotheses == drawn
        np.testing.assert_array_equal(res.pose, pose)


@pytest.mark.parametrize("h,p,q", [(1, 1, 1), (3, 7, 5), (40, 192, 192), (9, 256, 31)])
def test_overlap_kernel_equals_the_exhaustive_numpy_search(h, p, q):
    """The compiled nearest squared distance of every transformed point is the minimum of
    the explicitly summed squared differences (bitwise), and the overlap counts and sums
    those below d2."""
    from autosynth.nn.compiled.search import nearest_sq_dist

    rng = np.random.default_rng(h * 1000 + p + q)
    X, T = rng.normal(size=(h, p, 3)), rng.normal(size=(q, 3))
    X[0, 0] = T[-1]  # an exact hit: distance 0
    ref = ((X[:, :, None, :] - T[None, None]) ** 2).sum(-1).min(-1)
    out = np.empty((h, p))
    nearest_sq_dist(X, T, out)
    np.testing.assert_array_equal(out, ref)
    assert out[0, 0] == 0.0
    d2 = float(np.median(ref))
    cnt, sse = ransac._overlap(X, T, d2)
    np.testing.assert_array_equal(cnt, (ref < d2).sum(1))
    np.testing.assert_allclose(sse, np.where(ref < d2, ref, 0).sum(1), rtol=1e-12)


def test_recovers_the_pose_through_half_outliers_and_stops_early():
    src, tgt, R, t = _case(300, 0.5, seed=4)
    res = ransac.ransac_rigid(src, tgt, 0.02, 20000, np.random.default_rng(0))
    assert np.degrees(Rotation.from_matrix(res.pose[:3, :3] @ R.T).magnitude()) < 0.5
    assert np.linalg.norm(res.pose[:3, 3] - t) < 0.005
    assert 145 <= res.inliers <= 165  # the 150 true matches, and outliers that happen to land near the surface
    # 50% inliers need log(0.001) / log(1 - 0.5^3) = 52 samples at 0.999: one chunk, not 20000
    assert res.hypotheses == ransac.CHUNK
    again = ransac.ransac_rigid(src, tgt, 0.02, 20000, np.random.default_rng(0))
    np.testing.assert_array_equal(again.pose, res.pose)


def test_too_few_or_no_consistent_correspondences_give_the_identity():
    src, tgt, _, _ = _case(2, 0.0, seed=1)
    assert ransac.ransac_rigid(src, tgt, 0.05, 100, np.random.default_rng(0)).inliers == 0
    src, tgt, _, _ = _case(10, 0.0, seed=1)
    assert ransac.ransac_rigid(src, tgt, 0.05, 100, np.random.default_rng(0), keep=[0, 1]).hypotheses == 0
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-1, 1, (6, 3)), rng.uniform(-50, 50, (6, 3))  # no triple fits within 1e-6
    res = ransac.ransac_rigid(a, b, 1e-6, 64, np.random.default_rng(0))
    assert res.inliers == 0 and np.array_equal(res.pose, np.eye(4)) and res.hypotheses == 64
    with pytest.raises(ValueError, match="distance"):
        ransac.ransac_rigid(a, b, 0.0, 10, np.random.default_rng(0))


def test_hypotheses_are_validated_by_overlap_not_by_their_correspondences():
    """Correct matches for a third of the points, the rest matched to wrong target points of
    the same surface: the overlap of the whole clouds still finds the pose, and counts
    nearly every source point as explained (a correspondence count would give a third)."""
    rng = np.random.default_rng(8)
    src = rng.uniform(-1, 1, size=(150, 3))
    R = Rotation.random(random_state=8).as_matrix()
    cloud = src @ R.T
    good = rng.permutation(150)[:50]
    other = np.setdiff1d(np.arange(150), good)
    tgt = cloud.copy()  # the same cloud, its points reordered:
    tgt[other] = cloud[rng.permutation(other)]  # wrong partners, except for the 50 good ones
    res = ransac.ransac_rigid(src, tgt, 0.02, 5000, np.random.default_rng(1))
    assert np.degrees(Rotation.from_matrix(res.pose[:3, :3] @ R.T).magnitude()) < 0.1
    assert res.inliers == 150


def test_triples_are_distinct_and_uniform_over_ordered_triples():
    n = 5
    tri = ransac.draw_triples(np.random.default_rng(0), n, 60000)
    assert ((tri[:, 0] != tri[:, 1]) & (tri[:, 0] != tri[:, 2]) & (tri[:, 1] != tri[:, 2])).all()
    assert tri.min() == 0 and tri.max() == n - 1
    code = (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2]
    counts = np.unique(code, return_counts=True)[1]
    assert len(counts) == n * (n - 1) * (n - 2)  # every ordered triple occurs
    assert stats.chisquare(counts).pvalue > 1e-3


def test_learned_registration_gives_identical_poses_with_one_and_two_threads():
    """BPNet (dense FPFH, learned path on, RANSAC pose head, Open3D ICP) on real LM-O model
    views: the poses' bytes agree between a 1-thread and a 2-thread process. With Open3D's
    multi-threaded correspondence RANSAC they did not."""
    digests = []
    for threads in (1, 2):
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        out = subprocess.run([sys.executable, "-m", "tests.support.thread_poses", str(threads)], env=env,
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        digests.append(out.stdout.split()[-1])
    assert digests[0] == digests[1]
