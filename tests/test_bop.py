"""BOP reader on real model files + written scenes; round trip through the scoring."""

import json
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from autosynth.bop import BopDataset
from autosynth.errors import InputError
from autosynth.eval.evaluate import evaluate
from autosynth.eval.results_csv import Estimate, read_results_csv, write_results_csv
from autosynth.eval.score import SUMMARY_KEYS


def test_real_models_and_info(bop_scenes, data_dir):
    ds = BopDataset(bop_scenes, "lmo", model_points=500)
    info = json.loads((data_dir / "bop_lmo" / "models" / "models_info.json").read_text())
    for o in (1, 5, 6, 9):
        m = ds.model(o)
        assert m.diameter == pytest.approx(info[str(o)]["diameter"] / 1000)
        assert not m.symmetric
        ext = m.vertices.max(0) - m.vertices.min(0)
        np.testing.assert_allclose(ext, [info[str(o)][k] / 1000 for k in ("size_x", "size_y", "size_z")], atol=1e-4)
        assert ds.model_points(o).shape == (500, 3)
    assert len(ds.model(1).eval_points) < len(ds.model(1).vertices)  # models_eval is used


def test_observed_points_lie_on_the_model_at_gt(bop_scenes):
    ds = BopDataset(bop_scenes, "lmo", max_observed=0)
    n = 0
    for inst in ds:
        n += 1
        assert inst.observed.dtype == np.float64 and inst.observed.shape[1] == 3
        assert inst.K.shape == (3, 3) and inst.pose_gt.shape == (4, 4)
        pm = (inst.observed - inst.pose_gt[:3, 3]) @ inst.pose_gt[:3, :3]
        model = ds.model(inst.obj_id)
        d, _ = cKDTree(model.vertices).query(pm)
        assert np.median(d) < 2.5e-3  # metres: exact depth, distance to the nearest vertex
    assert n == len(ds) == len(ds.targets)


def test_targets_fall_back_to_all_annotations(bop_scenes, tmp_path):
    root = tmp_path / "r"
    shutil.copytree(bop_scenes / "lmo", root / "lmo")
    (root / "lmo" / "test_targets_bop19.json").unlink()
    ds = BopDataset(root, "lmo")
    gi = json.loads((root / "lmo/test/000001/scene_gt_info.json").read_text())
    visible = sum(1 for im in gi.values() for g in im if g["visib_fract"] > 0)
    assert len(ds.targets) == visible


def _gt_estimates(ds):
    out = []
    for s, im in ds.images():
        for g in ds.target_gts(s, im):
            out.append(Estimate(s, im, g.obj_id, 1.0, g.pose.copy(), 0.5))
    return out


def test_round_trip_ground_truth_scores_perfectly(bop_scenes, tmp_path):
    ds = BopDataset(bop_scenes, "lmo")
    csv = write_results_csv(tmp_path / "gt.csv", _gt_estimates(ds))
    back = read_results_csv(csv)
    assert len(back) == len(ds)
    res = evaluate([f"file:{csv}"], bop_scenes, "lmo", out=tmp_path / "rep")
    s = res[f"file:{csv}"]
    assert s["n"] == len(ds)
    for k in SUMMARY_KEYS:
        assert s[k] == pytest.approx(1.0), k


def test_round_trip_known_perturbations(bop_scenes, tmp_path):
    ds = BopDataset(bop_scenes, "lmo")
    ests = _gt_estimates(ds)
    n = len(ests)
    half = n // 2
    for i, e in enumerate(ests):
        if i < half:  # 7 degrees about the model centre: counts at 10 but not at 5 degrees
            e.pose[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(7)]).as_matrix() @ e.pose[:3, :3]
        else:  # 1.5 cm along x: counts at 2 cm but not at 1 cm
            e.pose[:3, 3] += [0.015, 0, 0]
    csv = write_results_csv(tmp_path / "p.csv", ests)
    s = evaluate([f"file:{csv}"], bop_scenes, "lmo")[f"file:{csv}"]
    assert s["R@5deg"] == pytest.approx((n - half) / n) and s["R@10deg"] == 1.0
    assert s["t@1cm"] == pytest.approx(half / n) and s["t@2cm"] == 1.0
    assert 0 < s["AR_MSSD"] < 1 and 0 < s["AR"] < 1
    # a 1.5 cm shift is 0.15 d for a 10 cm object: MSSD recall over 0.05..0.5 d is known
    shift = ests[half:]
    d = {o: ds.model(o).diameter for o in {e.obj_id for e in shift}}
    # with the rotations counted separately, the shifted ones are correct at th > 0.015 / d
    expect_shift = np.mean([[0.015 / d[e.obj_id] < th for th in np.arange(0.05, 0.51, 0.05)] for e in shift], axis=0)
    q = write_results_csv(tmp_path / "q.csv", shift)
    rot = evaluate([f"file:{q}"], bop_scenes, "lmo")[f"file:{q}"]
    assert rot["AR_MSSD"] == pytest.approx(expect_shift.mean() * len(shift) / n, abs=1e-9)


def test_missing_estimates_and_max_instances(bop_scenes, tmp_path):
    ds = BopDataset(bop_scenes, "lmo")
    ests = _gt_estimates(ds)
    csv = write_results_csv(tmp_path / "few.csv", ests[:3])
    s = evaluate([f"file:{csv}"], bop_scenes, "lmo")[f"file:{csv}"]
    assert s["AR"] == pytest.approx(3 / len(ests)) and s["R@5deg"] == pytest.approx(3 / len(ests))
    s = evaluate([f"file:{csv}"], bop_scenes, "lmo", max_instances=3)[f"file:{csv}"]
    assert s["n"] == 3 and s["AR"] == pytest.approx(1.0)


def _copy(bop_scenes, tmp_path):
    root = tmp_path / "bad"
    shutil.copytree(bop_scenes / "lmo", root / "lmo")
    return root, root / "lmo"


@pytest.mark.parametrize("case", ["models_info", "scene_gt_json", "cam_K", "rotation", "depth", "mask",
                                  "targets", "mesh", "no_split"])
def test_malformed_files_are_named(bop_scenes, tmp_path, case):
    root, d = _copy(bop_scenes, tmp_path)
    sc = d / "test" / "000001"
    if case == "models_info":
        (d / "models/models_info.json").write_text('{"1": {"diameter": -3}}')
        bad = "models_info.json"
    elif case == "scene_gt_json":
        (sc / "scene_gt.json").write_text("{not json")
        bad = "scene_gt.json"
    elif case == "cam_K":
        j = json.loads((sc / "scene_camera.json").read_text())
        j["0"]["cam_K"] = [1, 2, 3]
        (sc / "scene_camera.json").write_text(json.dumps(j))
        bad = "scene_camera.json"
    elif case == "rotation":
        j = json.loads((sc / "scene_gt.json").read_text())
        j["0"][0]["cam_R_m2c"] = [2, 0, 0, 0, 1, 0, 0, 0, 1]
        (sc / "scene_gt.json").write_text(json.dumps(j))
        bad = "scene_gt.json"
    elif case == "depth":
        (sc / "depth" / "000000.png").write_bytes(b"not a png")
        bad = "000000.png"
    elif case == "mask":
        (sc / "mask_visib" / "000000_000000.png").unlink()
        bad = "000000_000000.png"
    elif case == "targets":
        (d / "test_targets_bop19.json").write_text('[{"scene_id": 1}]')
        bad = "test_targets_bop19.json"
    elif case == "mesh":
        (d / "models" / "obj_000001.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
        bad = "obj_000001.ply"
    else:
        shutil.rmtree(d / "test")
        bad = "test"
    with pytest.raises(InputError) as ei:
        ds = BopDataset(root, "lmo")
        for _ in ds:
            pass
    assert bad in str(ei.value)


def test_check_bop_root(bop_scenes, tmp_path):
    from autosynth.bop import check_bop_root

    assert check_bop_root(bop_scenes, "lmo") == bop_scenes / "lmo"
    for args in ((tmp_path, "lmo"), (bop_scenes, ""), (bop_scenes, "lmo", "val")):
        with pytest.raises(InputError):
            check_bop_root(*args)


def test_symmetric_object_posed_at_its_symmetry(tmp_path):
    """A box declared symmetric (180 deg about z) in models_info.json: an estimate at the
    symmetry is wrong by 180 deg for the rotation mAP but right for ADD-S, MSSD, MSPD, VSD."""
    import trimesh

    from autosynth.eval.render_bop import SceneOptions, named_camera, write_scenes
    from autosynth.geometry.sensor import NoiseModel

    src = tmp_path / "src" / "models"
    src.mkdir(parents=True)
    box = trimesh.creation.box(extents=(60.0, 40.0, 20.0))  # mm
    box.export(src / "obj_000001.ply", encoding="ascii")
    diam = float(np.linalg.norm([60, 40, 20]))
    flip = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    (src / "models_info.json").write_text(json.dumps({"1": {"diameter": diam, "symmetries_discrete": [flip]}}))
    write_scenes(tmp_path / "bop", "box", src, 1, 2, seed=0, noise=NoiseModel.none(),
                 camera=named_camera("lm", 0.5), options=SceneOptions(distance_m=(0.4, 0.5)))
    ds = BopDataset(tmp_path / "bop", "box")
    assert ds.model(1).symmetric
    S = np.array(flip, float).reshape(4, 4)
    ests = [Estimate(s, im, g.obj_id, 1.0, g.pose @ S, 0.1) for s, im in ds.images() for g in ds.target_gts(s, im)]
    csv = write_results_csv(tmp_path / "sym.csv", ests)
    m = evaluate([f"file:{csv}"], tmp_path / "bop", "box")[f"file:{csv}"]
    assert m["n"] == len(ests) == 2
    assert m["R@20deg"] == 0.0 and m["t@1cm"] == 1.0
    assert m["ADD@0.1d"] == 1.0 and m["AR_MSSD"] == 1.0 and m["AR_MSPD"] == 1.0
    assert m["AR_VSD"] > 0.95
