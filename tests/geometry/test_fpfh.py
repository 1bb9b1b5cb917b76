"""`autosynth.geometry.fpfh` against Open3D's ``compute_fpfh_feature``, its reference.

Three implementations are compared on real and synthetic clouds: Open3D, the Numba
kernel, and a plain NumPy transcription of the definition (brute-force neighbours, no
kd-tree, no pair sharing) with switches that each break one rule of the definition. The
unbroken NumPy version and the kernel must agree with Open3D to 1e-9 (the histograms
run to 100..200; the NumPy version sums neighbours by distance as Open3D does and agrees
to the last bit on sampled clouds, the kernel sums them in kd-tree pair order and agrees
to about 1e-13); every broken version must disagree on some cloud by more than 1, which
shows the clouds and the tolerance do check that rule.

Strictness: the only inputs where the kernel may legitimately differ from Open3D are ties
at the ``max_nn`` boundary (two distinct points at exactly the ``max_nn``-th distance,
which Open3D's kd-tree resolves by its visiting order). `test_clouds_have_no_boundary_ties`
proves the test clouds have none, so every row of every cloud is compared at 1e-9.
"""

from __future__ import annotations

import numpy as np
import pytest

from autosynth.geometry import fpfh as F
from tests.support.common import BUNNY_SMALL, DATA

TOL = 1e-9


# ----------------------------------------------------------------------------- clouds


def _estimated_normals(pts, radius):
    """Open3D's normals, oriented away from the centroid (as the learned features do)."""
    from autosynth._o3d import o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    n = np.asarray(pcd.normals).copy()
    n[np.einsum("ij,ij->i", n, pts - pts.mean(0)) < 0] *= -1.0
    return n


def _bunny():
    from autosynth.geometry.meshio import load_object

    pts = np.asarray(load_object(BUNNY_SMALL).points, dtype=np.float64)  # 1889 scanned points, unit sphere
    return pts, _estimated_normals(pts, 0.08), 0.15, 100


def _bunny_view():
    """A partial view: the points of the finer scan facing a camera on +z, thinned."""
    from autosynth.geometry.meshio import load_object

    pts = np.asarray(load_object(DATA / "stanford_bunny" / "bun_zipper_res2.ply").points, dtype=np.float64)
    n = _estimated_normals(pts, 0.05)
    seen = pts[n[:, 2] > 0.2]
    pts = seen[np.random.default_rng(1).permutation(len(seen))[:2500]]
    return pts, _estimated_normals(pts, 0.06), 0.12, 100


def _sphere():
    """Uniform samples of the unit sphere with exact normals, a random third flipped (the
    swap rule then decides which normal leads)."""
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1500, 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    n = x * np.where(rng.random(1500) < 0.3, -1.0, 1.0)[:, None]
    return x, n, 0.25, 100


def _box():
    """A box whose face points lie exactly on the face planes with exact axis normals
    (a1 = a2 = 0 and zero components of d: the pair features' sign-of-zero cases), plus
    opposite normals on the thin sides (atan2 at +-pi)."""
    rng = np.random.default_rng(3)
    h = np.array([0.5, 0.3, 0.08])
    pts, nrm = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            q = rng.uniform(-1.0, 1.0, size=(300, 3)) * h
            q[:, axis] = sign * h[axis]
            n = np.zeros((300, 3))
            n[:, axis] = sign
            pts.append(q)
            nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm), 0.2, 100


def _pipeline_box():
    """What the learned networks' features see: a voxel-thinned box surface (the thin
    box of the benchmarks) with Open3D's normals, nearly parallel on the faces."""
    import trimesh

    from autosynth.registration.learned.models import voxel_downsample

    mesh = trimesh.creation.box(extents=(1.0, 0.6, 0.3))
    pts = np.asarray(trimesh.sample.sample_surface(mesh, 8192, seed=4)[0], dtype=np.float64)
    thin = voxel_downsample(pts, 0.03)
    return thin, _estimated_normals(thin, 0.06), 0.15, 100


def _duplicates_and_isolated():
    """Random surface patch with exact copies (same normals), isolated points (no
    neighbour), an isolated pair, and an isolated point with its copy (only distance-0
    neighbours)."""
    rng = np.random.default_rng(5)
    base = rng.uniform(-1, 1, size=(600, 3)) * [1.0, 1.0, 0.05]
    nb = _estimated_normals(base, 0.25)
    dup = rng.choice(600, 120, replace=False)
    far = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, 0, 10.0], [-10.0, 0, 0]])
    pair = np.array([[20.0, 20.0, 20.0], [20.05, 20.0, 20.0]])
    lone = np.array([[-20.0, 5.0, 1.0], [-20.0, 5.0, 1.0]])
    pts = np.concatenate([base, base[dup], far, pair, lone])
    n = np.concatenate([nb, nb[dup], np.tile([[0.0, 0.0, 1.0]], (8, 1))])
    return pts, n, 0.2, 100


def _lattice_edge():
    """A 7 x 7 planar lattice (spacing 1) with radius exactly 2: the points at distance
    exactly 2 are out (the search is strict); fewer than max_nn points, so no boundary tie."""
    g = np.stack(np.meshgrid(np.arange(7.0), np.arange(7.0), indexing="ij"), -1).reshape(-1, 2)
    pts = np.concatenate([g, np.zeros((len(g), 1))], 1)
    rng = np.random.default_rng(6)
    n = rng.normal(size=pts.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return pts, n, 2.0, 100


def _flat_antiparallel():
    """Exactly coplanar points whose normals are +-z up to 1e-16 (as estimated on a flat
    face): a1, a2 ~ 1e-16, where |a2| > |a1| and acos(|a1|) > acos(|a2|) disagree, and
    opposite normals put atan2 at +-pi, so the swap decides the bin (0 or 10)."""
    rng = np.random.default_rng(12)
    pts = np.concatenate([rng.uniform(-1, 1, size=(800, 2)), np.zeros((800, 1))], 1)
    n = np.concatenate([rng.normal(scale=1e-16, size=(800, 2)), np.where(rng.random((800, 1)) < 0.5, -1.0, 1.0)], 1)
    return pts, n, 0.2, 100


def _axis_line():
    """Points on the y axis, normals alternately +z and +x: v = d x n1 is exactly +-x,
    so v.n2 = 1 exactly and its bin, floor(11), must be clamped to 10."""
    pts = np.stack([np.zeros(40), np.arange(40) * 0.05, np.zeros(40)], 1)
    n = np.tile([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], (20, 1))
    return pts, n, 0.2, 100


def _dense_capped():
    """A dense patch where most balls hold more than max_nn points (the cap at max_nn)."""
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1, 1, size=(1200, 3)) * [1.0, 1.0, 0.02]
    return pts, _estimated_normals(pts, 0.2), 0.3, 40


CLOUDS = {"bunny": _bunny, "bunny_view": _bunny_view, "sphere": _sphere, "box": _box,
          "pipeline_box": _pipeline_box, "duplicates": _duplicates_and_isolated, "lattice_edge": _lattice_edge,
          "dense_capped": _dense_capped, "flat_antiparallel": _flat_antiparallel, "axis_line": _axis_line}
_CACHE: dict = {}


def cloud(name):
    if name not in _CACHE:
        _CACHE[name] = CLOUDS[name]()
    return _CACHE[name]


def open3d_fpfh(name):
    key = ("o3d", name)
    if key not in _CACHE:
        pts, n, r, k = cloud(name)
        _CACHE[key] = F.fpfh_open3d(pts, n, r, k)
    return _CACHE[key]


#: points of a cloud kept for the pure-NumPy reference (its pair loop is ~1000x slower
#: than the kernel); the radius is scaled so a ball still holds about as many points
SMALL = 500


def small_cloud(name):
    """``cloud(name)`` thinned to at most `SMALL` points for the NumPy reference: a fixed
    random subset, the radius grown by the square root of the thinning (the clouds are
    surfaces, so balls keep about their neighbour counts), with its own Open3D features."""
    key = ("small", name)
    if key not in _CACHE:
        pts, n, r, k = cloud(name)
        if len(pts) > SMALL:
            keep = np.sort(np.random.default_rng(13).permutation(len(pts))[:SMALL])
            r = r * float(np.sqrt(len(pts) / SMALL))
            pts, n = pts[keep], n[keep]
        _CACHE[key] = (pts, n, r, k), F.fpfh_open3d(pts, n, r, k)
    return _CACHE[key]


# ------------------------------------------------------------------ NumPy reference


def _reference_neighbours(p, r, max_nn, inclusive=False, cap=True, keep_first=False):
    """Per point: (neighbour indices, squared distances), brute force, stable order."""
    dx = p[:, None, 0] - p[None, :, 0]
    dy = p[:, None, 1] - p[None, :, 1]
    dz = p[:, None, 2] - p[None, :, 2]
    d2 = dx * dx + dy * dy + dz * dz
    rows = []
    for i in range(len(p)):
        o = np.argsort(d2[i], kind="stable")
        o = o[(d2[i, o] <= r * r) if inclusive else (d2[i, o] < r * r)]
        if cap:
            o = o[:max_nn]
        o = o if keep_first else o[1:]
        rows.append((o, d2[i, o]))
    return rows


def reference_fpfh(p, nrm, r, max_nn, *, swap="abs", bins=11, clamp=True, f0="atan2", incr="m", with_self=False,
                   inclusive=False, cap=True, weight="inv_d2", skip_zero=True, self_term=True, norm="third"):
    """The definition in NumPy; each keyword other than its default breaks one rule."""
    rows = _reference_neighbours(p, r, max_nn, inclusive, cap, keep_first=with_self)
    i_e = np.concatenate([np.full(len(o), i) for i, (o, _) in enumerate(rows)]).astype(np.int64)
    j_e = np.concatenate([o for o, _ in rows]).astype(np.int64)
    d2_e = np.concatenate([d for _, d in rows])
    m = np.array([len(o) for o, _ in rows])
    with np.errstate(divide="ignore", invalid="ignore"):
        d = p[j_e] - p[i_e]
        dist = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        n1, n2 = nrm[i_e], nrm[j_e]
        a1 = (n1[:, 0] * d[:, 0] + n1[:, 1] * d[:, 1] + n1[:, 2] * d[:, 2]) / dist
        a2 = (n2[:, 0] * d[:, 0] + n2[:, 1] * d[:, 1] + n2[:, 2] * d[:, 2]) / dist
        s = {"abs": np.abs(a2) > np.abs(a1), "acos": np.arccos(np.abs(a1)) > np.arccos(np.abs(a2)),
             "none": np.zeros(len(a1), bool)}[swap]
        n1, n2 = np.where(s[:, None], n2, n1), np.where(s[:, None], n1, n2)
        d = np.where(s[:, None], d * -1.0, d)
        third = np.where(s, -a2, a1)

        def cross(a, b):
            return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                             a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], 1)

        def dot(a, b):
            return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]

        v = cross(d, n1)
        vn = np.sqrt(dot(v, v))
        v = v / vn[:, None]
        w = cross(n1, v)
        g0 = np.arctan2(dot(w, n2), dot(n1, n2)) if f0 == "atan2" else np.arctan(dot(w, n2) / dot(n1, n2))
        g1 = dot(v, n2)
        ok = (dist != 0) & (vn != 0)
        g0, g1, g2 = (np.where(ok, g, 0.0) for g in (g0, g1, third))
    h = [np.floor(bins * (g0 + np.pi) / (2.0 * np.pi)), np.floor(bins * (g1 + 1.0) * 0.5),
         np.floor(bins * (g2 + 1.0) * 0.5)]
    h = [np.clip(x, 0, 10) if clamp else np.clip(x, 0, 32 - 11 * t) for t, x in enumerate(h)]
    spfh = np.zeros((len(p), 33))
    inc = np.where(m > 0, 100.0 / np.maximum(m if incr == "m" else m + 1, 1), 0.0)
    for t in range(3):
        np.add.at(spfh, (i_e, h[t].astype(np.int64) + 11 * t), inc[i_e])
    use = d2_e != 0 if skip_zero else np.ones(len(d2_e), bool)
    wt = d2_e if weight == "inv_d2" else np.sqrt(d2_e)
    with np.errstate(divide="ignore", invalid="ignore"):
        vals = spfh[j_e[use]] / wt[use][:, None]
    out = np.zeros((len(p), 33))
    np.add.at(out, i_e[use], vals)
    sums = np.zeros((len(p), 3))
    for t in range(3):
        np.add.at(sums[:, t], np.repeat(i_e[use], 11), vals[:, 11 * t:11 * t + 11].ravel())
    if norm == "third":
        with np.errstate(divide="ignore"):
            scale = np.where(sums != 0, 100.0 / sums, 0.0)
        out = out * np.repeat(scale, 11, axis=1)
    if self_term:
        out = out + spfh
    out[m == 0] = 0.0
    return out


def _diff(a, b):
    with np.errstate(invalid="ignore"):
        d = np.abs(a - b)
    return float(np.nanmax(np.where(np.isnan(d), np.inf, d)))


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_kernel_equals_open3d(name):
    pts, n, r, k = cloud(name)
    ref = open3d_fpfh(name)
    got = F.fpfh(pts, n, r, k)
    assert got.shape == (len(pts), 33) and got.dtype == np.float64
    assert _diff(got, ref) <= TOL
    # the histograms are not degenerate: most rows have neighbours, each third sums to ~200
    assert (np.abs(got[:, :11].sum(1) - 200.0) < 1e-6).mean() > 0.9


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_numpy_reference_equals_open3d(name):
    (pts, n, r, k), ref = small_cloud(name)
    assert _diff(reference_fpfh(pts, n, r, k), ref) <= TOL


@pytest.mark.parametrize("max_nn", [1, 2, 10, 30])
def test_small_max_nn(max_nn):
    pts, n, r, _ = cloud("bunny")
    assert _diff(F.fpfh(pts, n, r, max_nn), F.fpfh_open3d(pts, n, r, max_nn)) <= TOL


#: one broken rule each, and the clouds on which it must show
MUTATIONS = {
    "no swap rule": ({"swap": "none"}, ["sphere", "bunny"]),
    "swap by acos (the source's form, not the build's)": ({"swap": "acos"}, ["flat_antiparallel"]),
    "10 bins per feature": ({"bins": 10}, ["sphere", "bunny"]),
    "bins not clamped to [0, 10]": ({"clamp": False}, ["axis_line"]),
    "atan instead of atan2": ({"f0": "atan"}, ["sphere", "bunny"]),
    "increment 100 / (m + 1)": ({"incr": "m+1"}, ["bunny"]),
    "the point itself not skipped": ({"with_self": True}, ["bunny"]),
    "radius inclusive": ({"inclusive": True}, ["lattice_edge"]),
    "max_nn ignored": ({"cap": False}, ["dense_capped"]),
    "weights 1 / distance": ({"weight": "inv_d"}, ["bunny"]),
    "zero distances not skipped": ({"skip_zero": False}, ["duplicates"]),
    "SPFH(i) not added": ({"self_term": False}, ["bunny"]),
    "thirds not normalised": ({"norm": "none"}, ["bunny"]),
}


@pytest.mark.parametrize("what", sorted(MUTATIONS))
def test_each_rule_is_checked(what):
    """A kernel that broke this rule would fail `test_kernel_equals_open3d`."""
    kw, names = MUTATIONS[what]
    for name in names:
        (pts, n, r, k), ref = small_cloud(name)
        assert _diff(reference_fpfh(pts, n, r, k, **kw), ref) > 1.0, (what, name)


def test_clouds_have_no_boundary_ties():
    """No row of any test cloud has two distinct points at the max_nn-th distance, so the
    comparisons above are strict on every row."""
    clouds = [cloud(name) for name in CLOUDS] + [small_cloud(name)[0] for name in CLOUDS]
    for ci, (pts, _, r, k) in enumerate(clouds):
        full = F.hybrid_neighbours(pts, r, 10**6)
        for i in range(len(pts)):
            d2 = full.dist2[full.indptr[i]:full.indptr[i + 1]]
            idx = full.index[full.indptr[i]:full.indptr[i + 1]]
            if len(d2) >= k:  # row k - 1 (0-based, after the skipped self) is the first one left out
                assert not (d2[k - 2] == d2[k - 1] and (pts[idx[k - 2]] != pts[idx[k - 1]]).any()), (ci, i)


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_pair_sharing_equals_the_direct_loop(name):
    """Each pair's features are computed once for both orders (exact by the swap rule)
    except where the reversal is not bitwise exact; the box cloud is full of those."""
    pts, n, r, k = cloud(name)
    np.testing.assert_array_equal(F.spfh(pts, n, r, k), F.spfh_direct(pts, n, r, k))


@pytest.mark.parametrize("name", ["duplicates", "dense_capped"])
def test_neighbours_match_open3d_search(name):
    from autosynth._o3d import o3d

    pts, _, r, k = cloud(name)
    nb = F.hybrid_neighbours(pts, r, k)
    tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    for i in range(len(pts)):
        _, idx, d2 = tree.search_hybrid_vector_3d(pts[i], r, k)
        idx, d2 = np.asarray(idx), np.asarray(d2)
        row = slice(nb.indptr[i], nb.indptr[i + 1])
        np.testing.assert_array_equal(np.sort(nb.dist2[row]), d2[1:])  # rows are in pair order
        # the first hit is the point or a copy of it; the rest are the same points
        assert d2[0] == 0.0 and (pts[idx[0]] == pts[i]).all()
        assert sorted(nb.index[row].tolist() + [i]) == sorted(idx.tolist()) or (pts[np.sort(idx)] == pts[np.sort(
            np.r_[nb.index[row], i])]).all()


def test_degenerate_inputs():
    n3 = np.array([[0.0, 0.0, 1.0]])
    assert F.fpfh(np.zeros((0, 3)), np.zeros((0, 3)), 0.1).shape == (0, 33)
    np.testing.assert_array_equal(F.fpfh(np.zeros((1, 3)), n3, 0.1), F.fpfh_open3d(np.zeros((1, 3)), n3, 0.1))
    two = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(F.fpfh(two, np.tile(n3, (2, 1)), 0.1), F.fpfh_open3d(two, np.tile(n3, (2, 1)), 0.1))
    # unnormalised and zero normals are taken as given, as Open3D takes them
    rng = np.random.default_rng(8)
    p, n = rng.normal(size=(300, 3)), rng.normal(size=(300, 3)) * 3.0
    n[:10] = 0.0
    assert _diff(F.fpfh(p, n, 1.0, 50), F.fpfh_open3d(p, n, 1.0, 50)) <= TOL


def test_bad_input():
    p, n = np.zeros((4, 3)), np.zeros((4, 3))
    for args, match in [((np.zeros((4, 2)), n, 0.1), "points must be"), ((p, np.zeros((3, 3)), 0.1), "normals must be"),
                        ((p, n, 0.0), "radius"), ((p, n, float("nan")), "radius"), ((p, n, 0.1, 0), "max_nn"),
                        ((p, n, 0.1, 2.5), "max_nn"), ((np.full((4, 3), np.nan), n, 0.1), "finite"),
                        ((p, np.full((4, 3), np.inf), 0.1), "finite")]:
        with pytest.raises(ValueError, match=match):
            F.fpfh(*args)


def test_deterministic_and_order_free():
    """Same input, same bits; permuting the points permutes the rows (no kd-tree leaks)."""
    pts, n, r, k = cloud("bunny")
    a = F.fpfh(pts, n, r, k)
    np.testing.assert_array_equal(a, F.fpfh(pts, n, r, k))
    perm = np.random.default_rng(9).permutation(len(pts))
    assert _diff(F.fpfh(pts[perm], n[perm], r, k), a[perm]) <= TOL


def test_learned_features_equal_the_open3d_path():
    """`_oriented_fpfh` (dense FPFH of BPNet / IDAM and training pairs) gives the same
    descriptors with the kernel as with Open3D's compute_fpfh_feature."""
    import trimesh

    from autosynth.registration.learned import descriptors

    dense = np.asarray(trimesh.sample.sample_surface(trimesh.creation.torus(1.0, 0.4), 3000, seed=10)[0])
    box = np.asarray(trimesh.sample.sample_surface(trimesh.creation.box(extents=(1.0, 0.6, 0.3)), 3000, seed=11)[0])
    out = {}
    for impl in ("open3d", "numba"):
        out[impl] = (descriptors.dense_fpfh_table(dense, 1.4, impl=impl)[1], descriptors.dense_fpfh_table(box, 0.6, impl=impl)[1],
                     descriptors._oriented_fpfh(dense[::4], 0.2, 0.4, np.zeros(3), impl))
    for a, b in zip(out["open3d"], out["numba"]):
        assert a.dtype == b.dtype == np.float32
        # float32 of values that agree to ~1e-13: equal but for a rare last-bit rounding
        assert np.abs(a - b).max() <= 2e-5 and (a == b).mean() > 0.999
    with pytest.raises(ValueError, match="impl"):
        descriptors._oriented_fpfh(dense[::4], 0.2, 0.4, np.zeros(3), "nope")


def test_fpfh_service_implementation_by_name():
    """``fpfh(impl=...)``: ``open3d`` is `fpfh_open3d` itself, ``numba`` the kernel; other names and
    neighbours handed to Open3D are refused."""
    pts, n, r, k = small_cloud("sphere")[0]
    np.testing.assert_array_equal(F.fpfh(pts, n, r, k, impl="open3d"), F.fpfh_open3d(pts, n, r, k))
    np.testing.assert_array_equal(F.fpfh(pts, n, r, k, impl="numba"), F.fpfh(pts, n, r, k))
    with pytest.raises(ValueError, match="impl"):
        F.fpfh(pts, n, r, k, impl="cuda")
    with pytest.raises(ValueError, match="neighbours"):
        F.fpfh(pts, n, r, k, neighbours=F.hybrid_neighbours(pts, r, k), impl="open3d")


def test_orient_normals():
    """Outward: away from the centre (default the centroid); camera: towards the viewpoint;
    none: as given; always a copy."""
    rng = np.random.default_rng(3)
    p = rng.normal(size=(200, 3))
    n = rng.normal(size=(200, 3))
    keep = n.copy()
    out = F.orient_normals(p, n, "outward")
    assert (np.einsum("ij,ij->i", out, p - p.mean(0)) >= 0).all() and np.array_equal(np.abs(out), np.abs(n))
    c = np.array([5.0, 0.0, 0.0])
    assert (np.einsum("ij,ij->i", F.orient_normals(p, n, "outward", centre=c), p - c) >= 0).all()
    vp = np.array([0.0, 0.0, -9.0])
    assert (np.einsum("ij,ij->i", F.orient_normals(p, n, "camera", viewpoint=vp), vp - p) >= 0).all()
    none = F.orient_normals(p, n, "none")
    assert np.array_equal(none, n) and none is not n
    assert np.array_equal(n, keep)  # the input is never flipped in place
    with pytest.raises(ValueError, match="orientation"):
        F.orient_normals(p, n, "inward")


def test_estimate_normals_sparse_fallback():
    """Open3D gives a point with too few neighbours a fixed (0, 0, 1); ``sparse_knn`` gives it the
    normal of its nearest points instead (here: points on the plane x = 0, normal +-x)."""
    rng = np.random.default_rng(4)
    p = np.c_[np.zeros(60), rng.uniform(-1, 1, size=(60, 2))]
    plain = F.estimate_normals(p, 1e-3, 30)
    np.testing.assert_allclose(np.abs(plain), np.tile([0.0, 0.0, 1.0], (60, 1)), atol=1e-12)
    fixed = F.estimate_normals(p, 1e-3, 30, sparse_knn=8)
    np.testing.assert_allclose(np.abs(fixed[:, 0]), 1.0, atol=1e-9)
