"""PPF voting: features against the direct formula, the hash table against a dict, the
alpha pose construction, voting and clustering, the overlap sweep, bad input."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autosynth.errors import InputError
from autosynth.eval.metrics import pose_errors
from autosynth.geometry.rotations import rotation_error_deg
from autosynth.registration import get_method
from autosynth.registration.baselines import features as F
from autosynth.registration.baselines import ppf as P
from autosynth.seeding import rng
from tests.support.cases import make_case, success


def _unit(v):
    return v / np.linalg.norm(v)


def _direct_feature(p1, n1, p2, n2):
    d = p2 - p1
    ang = lambda a, b: math.acos(max(-1.0, min(1.0, float(_unit(a) @ _unit(b)))))  # noqa: E731
    return [float(np.linalg.norm(d)), ang(n1, d), ang(n2, d), ang(n1, n2)]


def _oriented(g, n):
    p = g.normal(size=(n, 3))
    nn = g.normal(size=(n, 3))
    return p, nn / np.linalg.norm(nn, axis=1, keepdims=True)


@pytest.mark.parametrize("n", [1, 7, 50, 300])
def test_pair_features_match_direct_formula(n):
    g = rng(11, "ppf-feat", n)
    p1, n1 = _oriented(g, n)
    p2, n2 = _oriented(g, n)
    n2[0] = n1[0]  # parallel normals: angle exactly 0
    got = P.pair_features(p1, n1, p2, n2)
    want = np.array([_direct_feature(*x) for x in zip(p1, n1, p2, n2)])
    assert np.allclose(got, want, atol=1e-7)


def test_features_are_rigid_invariant():
    g = rng(12, "ppf-inv")
    p1, n1 = _oriented(g, 40)
    p2, n2 = _oriented(g, 40)
    R = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.3, -1.0, 2.0])
    a = P.pair_features(p1, n1, p2, n2)
    b = P.pair_features(p1 @ R.T + t, n1 @ R.T, p2 @ R.T + t, n2 @ R.T)
    assert np.allclose(a, b, atol=1e-9)


def test_align_to_x_and_alpha_pose_recover_a_rigid_motion():
    g = rng(13, "ppf-alpha")
    p1, n1 = _oriented(g, 60)
    p2, _ = _oriented(g, 60)
    n1[0] = [1.0, 0, 0]
    n1[1] = [-1.0, 0, 0]  # the two special cases of the alignment
    T = P.align_to_x(p1, n1)
    assert np.allclose(np.einsum("nij,nj->ni", T[:, :3, :3], n1), [1, 0, 0], atol=1e-9)
    assert np.allclose(np.einsum("nij,nj->ni", T[:, :3, :3], p1) + T[:, :3, 3], 0, atol=1e-9)
    R = Rotation.random(random_state=5).as_matrix()
    t = np.array([0.1, 0.2, -0.3])
    s1, s2, m1 = p1 @ R.T + t, p2 @ R.T + t, n1 @ R.T
    alpha = P.alpha_angles(s1, m1, s2) - P.alpha_angles(p1, n1, p2)
    poses = P.pose_from_pair(p1, n1, s1, m1, alpha)
    assert np.allclose(poses[:, :3, :3], R, atol=1e-8) and np.allclose(poses[:, :3, 3], t, atol=1e-8)


def test_model_table_matches_a_dict_of_pairs():
    g = rng(14, "ppf-table")
    p, n = _oriented(g, 20)
    step, astep = 0.4, 2 * np.pi / 12
    tab = P.build_model(p, n, step, astep)
    na = int(np.ceil(np.pi / astep)) + 1
    want = defaultdict(list)
    for i in range(20):
        for j in range(20):
            if i == j:
                continue
            f = _direct_feature(p[i], n[i], p[j], n[j])
            q = [math.floor(f[0] / step)] + [min(math.floor(x / astep), na - 1) for x in f[1:]]
            key = ((q[0] * na + q[1]) * na + q[2]) * na + q[3]
            want[key].append(i)
    assert len(tab.keys) == 380 and np.all(np.diff(tab.keys) >= 0)
    got = defaultdict(list)
    for k, r in zip(tab.keys.tolist(), tab.ref.tolist()):
        got[k].append(r)
    assert {k: sorted(v) for k, v in got.items()} == {k: sorted(v) for k, v in want.items()}


def test_vote_on_an_exact_copy_finds_the_pose():
    case = make_case(2, "full", source_points=1500)
    d = case.diameter
    mod = F.prepare(case.source, 0.06 * d, 0.12 * d, orient="outward")
    tab = P.build_model(mod.points, mod.normals, 0.06 * d, 2 * np.pi / 30)
    scene = F.transform(mod.points, case.T)
    normals = mod.normals @ case.T[:3, :3].T
    poses, votes = P.vote(tab, scene, normals, np.arange(0, len(scene), 7), d, 30)
    top = P.cluster_poses(poses, votes, 24.0, 0.1 * d)[0][1]
    r, t = pose_errors(top, case.T)
    assert r < 3.0 and t < 0.02 * d


def test_cluster_poses_groups_nearby_poses():
    base = np.eye(4)
    near = np.eye(4)
    near[:3, :3] = Rotation.from_euler("z", 5, degrees=True).as_matrix()
    far = np.eye(4)
    far[:3, 3] = [1.0, 0, 0]
    cl = P.cluster_poses(np.stack([base, near, far]), np.array([5.0, 4.0, 6.0]), 10.0, 0.1)
    assert [c[2] for c in cl] == [2, 1] and cl[0][0] == 9.0
    assert float(rotation_error_deg(cl[0][1][:3, :3], np.eye(3))) == pytest.approx(5 * 4 / 9, abs=0.3)


def test_clean_full_pair():
    case = make_case(0, "full")
    res = get_method("ppf").register(case.source, case.target)
    assert not res.failed, res.info
    assert success(res.pose, case), pose_errors(res.pose, case.T)
    assert res.info["target_normals"] == "outward"


def test_depth_view_in_camera_frame():
    case = make_case(0, "render")
    res = get_method("ppf").register(case.source, case.target)
    assert res.info["target_normals"] == "camera"
    assert not res.failed and success(res.pose, case), pose_errors(res.pose, case.T)


@pytest.mark.slow
@pytest.mark.parametrize("overlap", [1.0, 0.6])
def test_overlap_sweep_documented_success_rate(overlap):
    # documented: at least 4 of 5 random poses recovered at full overlap and a 60% cut
    meth = get_method("ppf")
    ok = 0
    for seed in range(5):
        case = make_case(seed, "full" if overlap == 1.0 else "cut", overlap=overlap)
        res = meth.register(case.source, case.target)
        ok += success(res.pose, case) and not res.failed
    assert ok >= 4


def test_deterministic_for_a_seed():
    case = make_case(3, "cut", source_points=1000, target_points=1000)
    a = get_method("ppf").register(case.source, case.target)
    b = get_method("ppf").register(case.source, case.target)
    # Open3D ICP reduces in parallel: equal up to rounding
    assert np.allclose(a.pose, b.pose, rtol=0, atol=1e-9) and a.failed == b.failed
    assert a.score == pytest.approx(b.score, abs=1e-9)


def test_bad_input():
    meth = get_method("ppf")
    case = make_case(0, "full", source_points=400, target_points=400)
    with pytest.raises(InputError, match="NaN"):
        meth.register(np.full((10, 3), np.nan), case.target)
    with pytest.raises(InputError, match="at least 3"):
        meth.register(case.source, case.target[:1])
    g = rng(15, "planar")
    plane = np.c_[g.uniform(size=(300, 2)), np.zeros(300)]
    res = meth.register(case.source, plane)
    assert res.failed and "planar" in res.info["reason"]
    res = meth.register(case.source, g.uniform(-0.05, 0.05, size=(400, 3)))
    assert res.failed
    with pytest.raises(InputError, match="target_normals"):
        get_method("ppf", target_normals="up")
    with pytest.raises(InputError, match="unknown ppf parameter"):
        get_method("ppf", steps=3)


def _scores_by_hand(ds, instances_csv, label):
    """Summary numbers of one method recomputed from its estimated poses (instances.csv)
    and the ground truth, models and cameras of the BOP folder ``ds``, with the metric
    definitions written out here (objects without symmetries): rotation angle of
    R_e R_g^T, translation distance, ADD = mean and MSSD = max over the model vertices of
    |T_e x - T_g x|, MSPD = max of the projected distance; recall = fraction of instances
    below each threshold (BOP'19: averaged over 0.05 .. 0.5 d, 5 .. 50 px x width / 640)."""
    import csv
    import json

    import trimesh
    from PIL import Image

    info = json.loads((ds / "models" / "models_info.json").read_text())
    with open(instances_csv) as fh:
        rows = [r for r in csv.DictReader(fh) if r["method"] == label]
    errs = []
    for r in rows:
        sc = ds / "test" / f"{int(r['scene_id']):06d}"
        im, obj = int(r["im_id"]), int(r["obj_id"])
        g = json.loads((sc / "scene_gt.json").read_text())[str(im)][int(r["gt_id"])]
        assert g["obj_id"] == obj and not {"symmetries_discrete", "symmetries_continuous"} & set(info[str(obj)])
        d = float(info[str(obj)]["diameter"])
        if r["found"] != "True":
            errs.append((np.inf,) * 6 + (d, 1.0))
            continue
        K = np.array(json.loads((sc / "scene_camera.json").read_text())[str(im)]["cam_K"]).reshape(3, 3)
        width = Image.open(sc / "depth" / f"{im:06d}.png").size[0]
        Rg, tg = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"], dtype=float)
        Re, te = np.array(r["R_est"].split(), dtype=float).reshape(3, 3), np.array(r["t_est_mm"].split(), dtype=float)
        v = np.asarray(trimesh.load(ds / "models" / f"obj_{obj:06d}.ply", process=False).vertices)
        xe, xg = v @ Re.T + te, v @ Rg.T + tg
        dist = np.linalg.norm(xe - xg, axis=1)
        pe, pg = xe @ K.T, xg @ K.T
        proj = np.linalg.norm(pe[:, :2] / pe[:, 2:] - pg[:, :2] / pg[:, 2:], axis=1)
        rot = np.degrees(np.arccos(np.clip((np.trace(Re @ Rg.T) - 1) / 2, -1, 1)))
        errs.append((rot, np.linalg.norm(te - tg) / 10, dist.mean() / d, dist.max(), proj.max(), 0, d, width / 640))
    e = np.array(errs, dtype=float)
    rot, t_cm, add_d, mssd, mspd, d, scale = e[:, 0], e[:, 1], e[:, 2], e[:, 3], e[:, 4], e[:, 6], e[:, 7]
    out = {f"R@{k}deg": float(np.mean(rot < k)) for k in (5, 10, 20)}
    out |= {f"t@{k}cm": float(np.mean(t_cm < k)) for k in (1, 2, 5)}
    out["ADD@0.1d"] = float(np.mean(add_d < 0.1))
    out["AR_MSSD"] = float(np.mean(mssd[:, None] < np.arange(0.05, 0.51, 0.05)[None] * d[:, None]))
    out["AR_MSPD"] = float(np.mean(mspd[:, None] < np.arange(5.0, 51.0, 5.0)[None] * scale[:, None]))
    return out


@pytest.mark.slow
def test_evaluate_cli_runs_the_global_methods(tmp_path, capsys):
    """`autosynth evaluate --method teaser --method super4pcs --method ppf` on a rendered scene."""
    import json

    from tests.support.common import DATA, run_cli, run_here

    root = tmp_path / "bop"
    r = run_cli("render-bop", "--preset", "smoke", "--out", str(root), "--models", str(DATA / "bop_lmo" / "models"),
                "--scenes", "1", "--images-per-scene", "1", "--seed", "2")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", "teaser", "--method", "super4pcs", "--method", "ppf",
                "--bop-root", str(root), "--dataset", "lmo", "--out", str(out), "--no-progress",
                "--set", "eval.max_instances=2", "--set", "eval.ppf.refine_top=2")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"teaser", "super4pcs", "ppf"}  # summary.json: {spec: entry}
    assert all(m["n"] == 2 for m in s.values())
    for m in s.values():
        want = _scores_by_hand(root / "lmo", out / "instances.csv", m["label"])
        assert {k: m[k] for k in want} == pytest.approx(want, abs=1e-9), m["label"]
        assert m["AR"] == pytest.approx((m["AR_VSD"] + m["AR_MSSD"] + m["AR_MSPD"]) / 3, abs=1e-12)
    assert s["ppf"]["provenance"]["eval_config"]["ppf"]["refine_top"] == 2
    r = run_here(capsys, "evaluate", "--preset", "smoke", "--method", "ppf", "--bop-root", str(root), "--dataset",
                 "lmo", "--out", str(tmp_path / "bad"), "--no-progress", "--set", "eval.ppf.angle_bins=2")  # in-process
    assert r.returncode == 2 and "angle_bins" in r.stderr and not (tmp_path / "bad").exists()
