"""BOP'19 and paper metrics against hand-worked cases and naive references."""

import itertools
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.bop import symmetry_transforms
from autosynth.eval import metrics as M
from autosynth.eval.matching import Group, average_recall, match_greedy, recall
from autosynth.geometry.raycast import ModelRenderer
from autosynth.geometry.render import Camera, render_depth

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


def _pose(R=np.eye(3), t=(0, 0, 0.8)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot(axis, deg):
    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(deg)).as_matrix()


# ---- naive references -------------------------------------------------------------------
def mssd_naive(Te, Tg, pts, syms):
    best = math.inf
    for S in syms:
        worst = 0.0
        for x in pts:
            xe = Te[:3, :3] @ x + Te[:3, 3]
            Tgs = Tg @ S
            xg = Tgs[:3, :3] @ x + Tgs[:3, 3]
            worst = max(worst, math.dist(xe, xg))
        best = min(best, worst)
    return best


def _proj(K, p):
    q = K @ p
    return q[:2] / q[2]


def mspd_naive(Te, Tg, K, pts, syms):
    best = math.inf
    for S in syms:
        worst = 0.0
        for x in pts:
            pe = _proj(K, Te[:3, :3] @ x + Te[:3, 3])
            Tgs = Tg @ S
            pg = _proj(K, Tgs[:3, :3] @ x + Tgs[:3, 3])
            worst = max(worst, math.dist(pe, pg))
        best = min(best, worst)
    return best


def vsd_naive(dt, de, dg, K, diameter, delta, taus):
    h, w = dt.shape

    def dist(d, u, v):
        x = (u - K[0, 2]) / K[0, 0] * d
        y = (v - K[1, 2]) / K[1, 1] * d
        return math.sqrt(x * x + y * y + d * d)

    inter, union, dists = 0, 0, []
    for v in range(h):
        for u in range(w):
            t, e, g = dist(dt[v, u], u, v), dist(de[v, u], u, v), dist(dg[v, u], u, v)
            vg = g > 0 and (g - t <= delta or t == 0)
            ve = e > 0 and (e - t <= delta or t == 0)
            ve = ve or (vg and e > 0)
            if vg or ve:
                union += 1
            if vg and ve:
                inter += 1
                dists.append(abs(g - e) / diameter)
    if union == 0:
        return [1.0] * len(taus)
    return [(sum(d >= tau for d in dists) + union - inter) / union for tau in taus]


# ---- hand-worked cases ----------------------------------------------------------------
def test_ground_truth_gives_zero_errors():
    r = seeding.rng(0)
    pts = r.normal(size=(200, 3)) * 0.05
    T = _pose(_rot([1, 2, 3], 40), (0.05, -0.02, 0.7))
    assert M.pose_errors(T, T) == (0.0, 0.0)
    assert M.add(T, T, pts) == 0 and M.adi(T, T, pts) == pytest.approx(0.0, abs=1e-12)
    syms = np.eye(4)[None]
    assert M.mssd(T, T, pts, syms) == 0 and M.mspd(T, T, K, pts, syms) == 0


def test_seven_degrees_and_fifteen_millimetres():
    Tg = _pose(_rot([0, 1, 0], 30))
    Te = Tg.copy()
    Te[:3, :3] = _rot([1, 1, 0], 7) @ Tg[:3, :3]
    Te[:3, 3] += [0.015, 0, 0]
    re_, te_ = M.pose_errors(Te, Tg)
    assert re_ == pytest.approx(7.0, abs=1e-9) and te_ == pytest.approx(0.015, abs=1e-12)
    assert 5 < re_ < 10 and 0.01 < te_ < 0.02


def test_rotation_error_matches_scipy_magnitude():
    r = seeding.rng(1)
    for _ in range(50):
        A = Rotation.random(random_state=r)
        B = Rotation.random(random_state=r)
        expect = math.degrees((A * B.inv()).magnitude())
        assert M.rotation_error_deg(A.as_matrix(), B.as_matrix()) == pytest.approx(expect, abs=1e-6)


def test_adds_of_symmetric_object_at_symmetry_is_zero_but_add_is_not():
    box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    pts = np.asarray(box.vertices)
    flip = _pose(_rot([0, 0, 1], 180), (0, 0, 0))  # a symmetry of the box
    Tg = _pose(_rot([1, 0, 1], 25), (0.02, 0.01, 0.8))
    Te = Tg @ flip
    assert M.adi(Te, Tg, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.add(Te, Tg, pts) > 0.05
    syms = np.stack([np.eye(4), flip])
    assert M.mssd(Te, Tg, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert M.mssd(Te, Tg, pts, syms[:1]) > 0.05


def test_symmetry_transforms_discrete_and_continuous():
    assert symmetry_transforms({"diameter": 1}).shape == (1, 4, 4)
    info = {"diameter": 100, "symmetries_discrete": [[-1, 0, 0, 10, 0, -1, 0, 20, 0, 0, 1, 0, 0, 0, 0, 1]]}
    S = symmetry_transforms(info)
    assert S.shape == (2, 4, 4) and np.allclose(S[0], np.eye(4))
    assert np.allclose(S[1][:3, 3], [0.010, 0.020, 0.0])  # mm -> m
    cont = {"diameter": 100, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    C = symmetry_transforms(cont)
    assert len(C) == math.ceil(math.pi / 0.01)
    angles = np.degrees(Rotation.from_matrix(C[:, :3, :3]).magnitude())
    assert angles.max() > 179 and np.all(np.abs(C[:, 2, :3] - [0, 0, 1]) < 1e-12)
    both = symmetry_transforms({**info, **cont})
    assert len(both) == 2 * len(C)
    # a continuous symmetry about an offset axis leaves points on the axis fixed
    off = symmetry_transforms({"diameter": 1, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5, 0, 0]}]})
    p = np.array([0.005, 0, 0.3])
    assert np.allclose(M.transform(p[None], off)[:, 0], p)


@pytest.mark.parametrize("n_pts,n_syms", [(1, 1), (5, 1), (17, 2), (40, 4)])
def test_mssd_mspd_match_naive(n_pts, n_syms):
    r = seeding.rng(2, n_pts, n_syms)
    pts = r.normal(size=(n_pts, 3)) * 0.05
    syms = [np.eye(4)] + [_pose(Rotation.random(random_state=r).as_matrix(), r.normal(size=3) * 0.01)
                          for _ in range(n_syms - 1)]
    syms = np.stack(syms)
    Tg = _pose(Rotation.random(random_state=r).as_matrix(), (0.01, 0.02, 0.9))
    Te = _pose(Rotation.random(random_state=r).as_matrix(), (0.0, 0.03, 0.85))
    assert M.mssd(Te, Tg, pts, syms) == pytest.approx(mssd_naive(Te, Tg, pts, syms), rel=1e-12)
    assert M.mspd(Te, Tg, K, pts, syms) == pytest.approx(mspd_naive(Te, Tg, K, pts, syms), rel=1e-12)


@pytest.mark.parametrize("n", [1, 3, 30, 200])
def test_add_adi_match_naive(n):
    from scipy.spatial import cKDTree

    r = seeding.rng(8, n)
    pts = r.normal(size=(n, 3)) * 0.05
    Tg = _pose(Rotation.random(random_state=r).as_matrix(), (0.01, 0.02, 0.9))
    Te = _pose(Rotation.random(random_state=r).as_matrix(), (0.0, 0.03, 0.85))
    pe = [Te[:3, :3] @ x + Te[:3, 3] for x in pts]
    pg = [Tg[:3, :3] @ x + Tg[:3, 3] for x in pts]
    add_ref = np.mean([math.dist(a, b) for a, b in zip(pe, pg)])
    adi_ref = np.mean([min(math.dist(b, a) for a in pe) for b in pg])
    assert M.add(Te, Tg, pts) == pytest.approx(add_ref, rel=1e-12)
    assert M.adi(Te, Tg, pts) == pytest.approx(adi_ref, rel=1e-9)
    assert M.adi(Te, Tg, pts, cKDTree(pts)) == pytest.approx(adi_ref, rel=1e-9)


def test_symmetry_chunks_give_the_same_answer(monkeypatch):
    r = seeding.rng(9)
    pts = r.normal(size=(50, 3)) * 0.05
    syms = symmetry_transforms({"diameter": 1, "symmetries_continuous": [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]},
                                 max_sym_disc_step=0.2)
    Tg = _pose(Rotation.random(random_state=r).as_matrix())
    Te = _pose(Rotation.random(random_state=r).as_matrix(), (0.01, 0, 0.8))
    whole = (M.mssd(Te, Tg, pts, syms), M.mspd(Te, Tg, K, pts, syms))
    monkeypatch.setattr(M, "_CHUNK", 120)  # 2 symmetries at a time
    assert (M.mssd(Te, Tg, pts, syms), M.mspd(Te, Tg, K, pts, syms)) == whole
    assert whole[0] == pytest.approx(mssd_naive(Te, Tg, pts, syms))


@pytest.mark.parametrize("h,w", [(1, 1), (4, 7), (12, 9), (24, 32)])
def test_vsd_matches_naive(h, w):
    r = seeding.rng(3, h, w)
    for trial in range(4):
        dt = np.where(r.random((h, w)) < 0.2, 0.0, r.uniform(0.70, 0.80, (h, w)))
        dg = np.where(r.random((h, w)) < 0.4, 0.0, r.uniform(0.70, 0.80, (h, w)))
        de = np.where((r.random((h, w)) < 0.4) | (dg == 0), 0.0, dg + r.normal(0, 0.01, (h, w)))
        de[r.random((h, w)) < 0.1] = 0.75  # estimate covers pixels the GT does not
        if trial == 3:
            dg[:] = 0
            de[:] = 0
        got = M.vsd(dt, de, dg, K, 0.1, 0.015, M.VSD_TAUS)
        np.testing.assert_allclose(got, vsd_naive(dt, de, dg, K, 0.1, 0.015, M.VSD_TAUS), atol=1e-12)
    # a crop with an offset equals the same pixels of the full image
    full = [np.where(r.random((h + 3, w + 5)) < 0.3, 0.0, r.uniform(0.7, 0.8, (h + 3, w + 5))) for _ in range(3)]
    crop = [a[2:2 + h, 4:4 + w] for a in full]
    for a in full:  # nothing outside the crop
        a[:2] = 0
        a[2 + h:] = 0
        a[:, :4] = 0
        a[:, 4 + w:] = 0
    np.testing.assert_allclose(M.vsd(*crop, K, 0.1, offset=(4, 2)), M.vsd(*full, K, 0.1))


def test_vsd_identical_renders_is_zero_and_disjoint_is_one():
    d = np.zeros((10, 10))
    d[2:6, 2:6] = 0.8
    assert np.all(M.vsd(d, d, d, K, 0.1) == 0)
    e = np.zeros_like(d)
    e[6:9, 6:9] = 0.8
    assert np.all(M.vsd(d + e, e, d, K, 0.1) == 1)


def test_batched_renderer_matches_single_render():
    cam = Camera(K, 160, 120)
    mesh = trimesh.creation.annulus(r_min=0.02, r_max=0.05, height=0.03)
    r = seeding.rng(4)
    poses = np.stack([_pose(Rotation.random(random_state=r).as_matrix(), (r.uniform(-0.05, 0.05), r.uniform(-0.05, 0.05),
                                                                            r.uniform(0.3, 0.6))) for _ in range(5)]
                     + [_pose(t=(0, 0, 0.04))])  # the camera inside the bounding box: full image
    ren = ModelRenderer(mesh.vertices, mesh.faces)
    crops = ren.render(poses, cam)
    for T, c in zip(poses, crops):
        ref, _ = render_depth([mesh], [T], cam)
        np.testing.assert_allclose(c.full(cam), ref, atol=2e-6)
    assert crops[0].depth.size < cam.width * cam.height


# ---- matching ---------------------------------------------------------------------------
def test_match_greedy_one_to_one_by_score():
    errs = np.array([[0.1, 0.2], [0.05, 0.3], [0.5, 0.5]])
    m = match_greedy(errs, np.array([0.9, 0.8, 0.7]), threshold=0.25)
    # est 0 (best score) takes gt 0 (lowest error), est 1 then only has gt 1 above the threshold
    assert m.tolist() == [0, -1, -1]
    m = match_greedy(errs, np.array([0.1, 0.8, 0.7]), threshold=0.25)
    assert m.tolist() == [1, 0, -1]
    assert match_greedy(errs, np.array([0.1, 0.8, 0.7]), threshold=0.25, n_top=1).tolist() == [-1, 0, -1]


def test_match_greedy_against_brute_force():
    """With one threshold, greedy-by-score equals the sequential brute-force definition."""
    r = seeding.rng(5)
    for E, G in itertools.product([0, 1, 2, 4], [1, 2, 3]):
        errs = r.random((E, G))
        scores = r.random(E)
        m = match_greedy(errs, scores, 0.6)
        taken = set()
        for e in sorted(range(E), key=lambda i: -scores[i]):
            ok = [g for g in range(G) if g not in taken and errs[e, g] < 0.6]
            expect = min(ok, key=lambda g: errs[e, g]) if ok else -1
            assert m[e] == expect
            if expect >= 0:
                taken.add(expect)


def test_recall_counts_targets_without_estimates():
    g1 = Group({"x": np.array([[0.1]])}, np.array([1.0]), 1, 1)
    g2 = Group({"x": np.zeros((0, 1))}, np.zeros(0), 1, 1)
    assert recall([g1, g2], "x", 0.2) == 0.5
    assert recall([g1, g2], "x", 0.05) == 0.0
    ar, rs = average_recall([g1], "x", [0.05, 0.2, 0.3, 0.4])
    assert ar == 0.75 and rs.tolist() == [0, 1, 1, 1]
