"""The depth-sensor model's statistics (`autosynth.geometry.sensor.NoiseModel`) and its calibration.

Noise tests use exact sampling distributions: chi-square for a variance with known mean,
F for a ratio of two variances, binomial for dropout counts, each at 99.9% two-sided, and
each with a deliberately wrong parameter that must fall outside (so the test can fail).
The calibration estimators (`experiments/sensor_calibration.py`) must recover the known
parameters of a synthetic frame, and give the documented numbers on the real YCB-V frame.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import trimesh
from scipy import stats

from autosynth.errors import InputError
from autosynth.geometry.render import Camera, render_depth
from autosynth.geometry.sensor import NoiseModel
from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "experiments"))
import sensor_calibration as sc  # noqa: E402

ALPHA = 1e-3  # 99.9% intervals


def _plane_depth(z: float, size: int = 200) -> np.ndarray:
    """A fronto-parallel plane at depth z filling a size x size image (exact depth z everywhere)."""
    cam = Camera.from_fov(size, size, 40.0)
    plane = trimesh.creation.box(extents=(4.0 * z, 4.0 * z, 0.002))
    T = np.eye(4)
    T[2, 3] = z + 0.001  # front face at z
    depth, _ = render_depth([plane], [T], cam)
    assert np.all(depth > 0) and np.allclose(depth, z, atol=1e-6)
    return depth


def _sum_sq_over_var(noisy: np.ndarray, clean: np.ndarray, sigma_m: float) -> tuple[float, int]:
    r = noisy.astype(np.float64) - clean.astype(np.float64)
    return float(np.sum(r * r) / sigma_m**2), r.size


def test_axial_noise_variance_in_chi_square_interval():
    z, std_mm = 0.8, 1.5
    clean = _plane_depth(z)
    noisy = NoiseModel(depth_std_mm=std_mm, edge_dropout=0.0, dropout=0.0).apply(clean, np.random.default_rng(11))
    sigma = std_mm * 1e-3 * (z / 1.0) ** 2
    lo, hi = stats.chi2.ppf([ALPHA / 2, 1 - ALPHA / 2], clean.size)
    q, n = _sum_sq_over_var(noisy, clean, sigma)  # known mean 0: sum r^2 / sigma^2 ~ chi2(n)
    assert lo <= q <= hi
    for wrong in (0.8, 1.2):  # a 20% wrong sigma is rejected
        qw, _ = _sum_sq_over_var(noisy, clean, wrong * sigma)
        assert not lo <= qw <= hi, wrong


def test_axial_noise_follows_z_squared_law():
    std_mm, z1, z2 = 2.0, 0.5, 1.5
    model = NoiseModel(depth_std_mm=std_mm, edge_dropout=0.0, dropout=0.0)
    c1, c2 = _plane_depth(z1), _plane_depth(z2)
    r1 = model.apply(c1, np.random.default_rng(1)).astype(np.float64) - c1
    r2 = model.apply(c2, np.random.default_rng(2)).astype(np.float64) - c2
    ratio = np.mean(r1 * r1) / np.mean(r2 * r2)  # ~ (z1/z2)^4 * F(n1, n2) (known zero means)
    lo, hi = stats.f.ppf([ALPHA / 2, 1 - ALPHA / 2], r1.size, r2.size)
    assert lo <= ratio / (z1 / z2) ** 4 <= hi
    assert not lo <= ratio / (z1 / z2) ** 2 <= hi  # a linear law is rejected
    assert not lo <= ratio / ((z1 / z2) ** 4 * 1.2**2) <= hi  # and a 20% wrong sigma at one depth


def _box_scene(width: int = 320, height: int = 240) -> tuple[np.ndarray, np.ndarray]:
    """A box in front of a plane that covers only part of the view (so there are no-return pixels)."""
    cam = Camera.from_fov(width, height, 60.0)
    plane = trimesh.creation.box(extents=(0.6, 0.5, 0.002))
    Tp = np.eye(4)
    Tp[:3, 3] = [0.15, 0.0, 1.0]
    box = trimesh.creation.box(extents=(0.15, 0.15, 0.15))
    a = math.radians(30)
    Tb = np.eye(4)
    Tb[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    Tb[:3, 3] = [-0.05, 0.0, 0.7]
    return render_depth([plane, box], [Tp, Tb], cam)


def _naive_edges(clean: np.ndarray, jump_m: float) -> np.ndarray:
    """The documented edge definition, pixel by pixel."""
    h, w = clean.shape
    edge = np.zeros((h, w), bool)
    for v in range(h):
        for u in range(w):
            if clean[v, u] <= 0:
                continue
            for dv, du in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                vv, uu = v + dv, u + du
                if 0 <= vv < h and 0 <= uu < w and abs(float(clean[vv, uu]) - float(clean[v, u])) > jump_m:
                    edge[v, u] = True
    return edge


def _binom_ok(k: int, n: int, p: float) -> bool:
    return stats.binomtest(k, n, p).pvalue > ALPHA


def test_edge_dropout_rate_is_binomial_and_interior_is_kept():
    clean, _ = _box_scene()
    edge = _naive_edges(clean, 0.020)
    assert np.array_equal(edge, sc.edge_pixels(clean, 20.0))
    next_to_none = edge & (np.roll(clean, 1, 0) == 0) | edge & (np.roll(clean, -1, 1) == 0)
    assert next_to_none.sum() > 100  # the no-return border is part of the edge set
    interior = (clean > 0) & ~edge
    p = 0.3
    model = NoiseModel(depth_std_mm=1.0, edge_dropout=p, dropout=0.0)
    k = n = 0
    for seed in range(4):
        noisy = model.apply(clean, np.random.default_rng(seed))
        dropped = (clean > 0) & (noisy == 0)
        assert not dropped[interior].any()  # dropout = 0: interior pixels always keep their return
        k, n = k + int(dropped[edge].sum()), n + int(edge.sum())
    assert n > 3000
    assert _binom_ok(k, n, p)
    assert not _binom_ok(k, n, 1.2 * p) and not _binom_ok(k, n, 0.8 * p)


def test_random_dropout_rate_is_binomial_on_edges_and_interior():
    clean, _ = _box_scene()
    edge = sc.edge_pixels(clean, 20.0)
    interior = (clean > 0) & ~edge
    pe, pd = 0.3, 0.1
    noisy = NoiseModel(depth_std_mm=0.0, edge_dropout=0.0, dropout=pd).apply(clean, np.random.default_rng(5))
    dropped = (clean > 0) & (noisy == 0)
    ki, ni = int(dropped[interior].sum()), int(interior.sum())
    assert _binom_ok(ki, ni, pd)
    assert not _binom_ok(ki, ni, 1.2 * pd) and not _binom_ok(ki, ni, 0.8 * pd)
    assert _binom_ok(int(dropped[edge].sum()), int(edge.sum()), pd)
    # both together: an edge pixel survives both draws with probability (1 - pe)(1 - pd)
    noisy = NoiseModel(depth_std_mm=0.0, edge_dropout=pe, dropout=pd).apply(clean, np.random.default_rng(6))
    dropped = (clean > 0) & (noisy == 0)
    assert _binom_ok(int(dropped[edge].sum()), int(edge.sum()), 1 - (1 - pe) * (1 - pd))
    assert _binom_ok(int(dropped[interior].sum()), int(interior.sum()), pd)


TRUTH = NoiseModel(depth_std_mm=2.0, ref_distance_m=1.0, edge_dropout=0.4, edge_jump_mm=20.0, dropout=0.05)


@pytest.fixture(scope="module")
def synthetic():
    frame = sc.synthetic_frame(TRUTH, seed=3, depth_scale_mm=1.0)
    return frame, sc.fit_synthetic(frame, n_boot=60, seed=0)


def _mad_sigma_se(sigma: float, n: int) -> float:
    """Asymptotic standard error of 1.4826 * MAD for Gaussian data: sqrt(1.3605 / n) sigma."""
    return math.sqrt(1.3605 / n) * sigma


def test_calibration_recovers_known_noise(synthetic):
    frame, st = synthetic
    for key in ("axial", "local_plane"):
        ax = st["pooled"][key]
        est = ax["depth_std_mm_corrected"]
        tol = 4 * _mad_sigma_se(TRUTH.depth_std_mm, ax["n"])  # ~0.05 mm for n ~ 50k
        assert abs(est - TRUTH.depth_std_mm) < tol, (key, est, tol)
        se_median = 1.2533 * TRUTH.depth_std_mm * ax["median_z_m"] ** 2 / math.sqrt(ax["n"])
        assert abs(ax["bias_mm"]) < 4 * se_median + 1e-9
    ax = st["pooled"]["axial"]
    lo, hi = ax["ci95"]["depth_std_mm_corrected"]
    assert lo < TRUTH.depth_std_mm < hi
    rec = st["recommended"]
    assert rec["depth_scale"]["value"] == pytest.approx(frame.depth_scale_mm, abs=1e-9)
    assert st["pooled"]["quantisation"]["diff_fraction_on_storage_grid"] == 1.0


def test_calibration_recovers_known_dropout(synthetic):
    _, st = synthetic
    dr = st["pooled"]["dropout"]
    assert dr["ci95"]["dropout"][0] < TRUTH.dropout < dr["ci95"]["dropout"][1]
    assert dr["ci95"]["edge_dropout"][0] < TRUTH.edge_dropout < dr["ci95"]["edge_dropout"][1]
    # the profile: beyond the one-pixel edge ring only the random dropout is left
    far = [p for p in dr["profile"] if p["distance_px"] != 0]
    for p in far:
        if p["n"] > 200:
            assert p["ci95"][0] - 0.01 < TRUTH.dropout < p["ci95"][1] + 0.01


def _box_mask_error(frame: sc.SyntheticFrame, dilate_px: int) -> tuple[dict, np.ndarray]:
    """The box's mask error when its label is grown by ``dilate_px`` (as `fit_synthetic` sets it up)."""
    from scipy import ndimage

    box = frame.ids == 1
    grown = ndimage.binary_dilation(box, ndimage.generate_binary_structure(2, 1), iterations=dilate_px) if dilate_px else box
    label = np.where(grown, 2, np.where(frame.ids == 0, 1, 0))
    models = {1: np.where(frame.ids == 0, frame.clean, 0.0), 2: np.where(box, frame.clean, 0.0)}
    clean = sc.proxy_clean_depth(frame.measured, models, label)
    me = sc.mask_error_stats(frame.measured, models[2], clean, grown, behind_mm=30.0, agree_mm=5.0, other_labels=label == 1)
    return me, grown & ~box


def test_mask_error_estimator_finds_a_dilated_mask(synthetic):
    frame, st = synthetic
    exact = st["objects"]["box"]["mask_error"]
    assert exact["too_big"]["n"] == 0 and exact["too_small"]["n"] == 0 and exact["mean_offset_px"] == 0
    me, ring = _box_mask_error(frame, 2)
    # every ring pixel with a return sees the plane >= 0.2 m behind the box: all of them are found,
    # at distance 1 or 2 from the boundary, and nothing else is
    assert me["too_big"]["n"] == int((ring & (frame.measured > 0)).sum())
    assert me["too_big"]["max_px"] <= 2.0 + 1e-9 and me["too_small"]["n"] == 0
    assert 1.8 <= ring.sum() / me["n_boundary"] <= 2.2  # a 2-pixel ring: about 2 pixels per boundary pixel
    assert me["mean_offset_px"] == pytest.approx(me["too_big"]["n"] / me["n_boundary"])


def test_disparity_step_found_on_a_disparity_quantised_depth():
    rng = np.random.default_rng(0)
    c = 2.85e-3  # 1/m
    z_true = rng.uniform(1.0, 2.0, 40000)
    k = np.rint(1.0 / (c * z_true))
    stored = np.rint(1.0 / (k * c) * 1000) / 1000  # disparity steps, then stored in mm
    res = sc.disparity_step(stored.reshape(200, 200), n_boot=20, storage_step_m=1e-3)
    assert res["p_value"] < 1e-12
    assert res["c_per_m"] == pytest.approx(c, rel=0.003)
    plain = sc.disparity_step((np.rint(z_true * 1000) / 1000).reshape(200, 200), n_boot=5, storage_step_m=1e-3)
    assert plain["p_value"] > 1e-6  # no comb without disparity quantisation


@pytest.fixture(scope="module")
def real(data_dir):
    return sc.calibrate_ycbv(data_dir / "ycbv", n_boot=20, seed=0)


def test_real_frame_calibration_is_physical(real):
    for name, o in [*real["objects"].items(), ("pooled", real["pooled"])]:
        for key in ("axial", "axial_refined"):
            ax = o[key]
            assert ax["n"] > 10000, name
            assert 0.3 < ax["sigma_mm"] < 10 and 0.3 < ax["depth_std_mm"] < 10, (name, key)
            assert 0.45 < ax["median_z_m"] < 0.7 and abs(ax["bias_mm"]) < 5
            assert 0 <= ax["outlier_fraction"] < 0.2
        dr = o["dropout"]
        assert 0 <= dr["dropout"] < 0.3 and 0 <= dr["edge_dropout"] <= 1
    assert all(v > 0.98 for v in real["model_coverage_of_mask"].values())
    assert real["method"]["model_depth"] == {"009_gelatin_box": "hull", "025_mug": "surfel", "061_foam_brick": "hull"}
    for k, v in real["recommended"].items():
        assert np.isfinite(v["value"]), k


def test_real_frame_measured_values(real):
    """The numbers in docs/sensor.md, to two significant digits (deterministic: no random draw
    enters a point estimate; the intervals depend on n_boot and are not checked here)."""

    def sig2(x: float) -> float:
        return float(f"{x:.2g}")

    p, rec = real["pooled"], real["recommended"]
    assert sig2(p["axial"]["sigma_mm_corrected"]) == 1.3
    assert sig2(p["axial"]["bias_mm"]) == 0.68
    assert sig2(p["axial_refined"]["sigma_mm_corrected"]) == 1.1
    assert sig2(rec["noise_std_mm"]["value"]) == 3.6
    assert sig2(rec["noise_std_mm"]["at_gt_pose"]) == 4.1
    assert sig2(rec["noise_std_mm"]["lower_bound"]) == 1.0
    assert sig2(rec["edge_dropout"]["value"]) == 0.27
    assert sig2(rec["dropout"]["value"]) == 0.072
    assert rec["depth_scale"]["value"] == 1.0
    assert sig2(rec["depth_scale"]["disparity_step_c_per_m"]) == 0.0029
    assert sig2(rec["mask_error_px"]["value"]) == 0.076
    objs = real["objects"]
    assert [sig2(objs[n]["axial_refined"]["depth_std_mm_corrected"]) for n in objs] == [3.6, 3.4, 3.6]
    assert [sig2(objs[n]["dropout"]["edge_dropout"]) for n in objs] == [0.68, 0.15, 0.69]


def test_bad_frame_names_the_file(tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "data").mkdir()
    with pytest.raises(InputError, match="000001-depth.png"):
        sc.load_ycbv_frame(tmp_path)
