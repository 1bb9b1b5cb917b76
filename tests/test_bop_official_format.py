"""The BOP reader and results files against the official format, not the project's writer.

The fixture below is hand-built in the layout and with the conventions of the files BOP
ships (checked against the real LM-O test split, scene 2):

* ``scene_gt.json`` rotations rounded to 8 decimals, one of them (annotation 0 of image 3)
  with the real files' defect: it is ``Q diag(1.001, 1.001, 1.0009)`` for an exact
  rotation ``Q``, so max |R R^T - I| = 2.0e-3 and det R = 1.0029, the worst values of
  the real LM-O scene 2 (``1.001**2 - 1 = 0.002001``; ``1.001**2 * 1.0009 = 1.0029028``);
* translations in mm; ``depth_scale`` 0.1 (depth PNG value x 0.1 = mm), 16-bit depth;
* ``scene_camera.json`` with ``cam_R_w2c`` / ``cam_t_w2c`` (rounded the same way);
* ``scene_gt_info.json`` with ``visib_fract`` 0 for a fully occluded annotation;
* ``test_targets_bop19.json`` with ``inst_count`` 2 (two boxes in image 3);
* models in mm, ``models_info.json`` with ``symmetries_discrete`` (flattened row-major 4x4,
  translation in mm) and ``symmetries_continuous`` (axis, offset in mm).

Only the depth images and masks are computed (ray-cast from the poses, as a sensor would
see them); every JSON file is written out literally. Expected values are worked by hand
in the comments.

Objects: obj 1 is a 60 x 40 x 20 mm box centred at its origin (diameter
sqrt(60^2 + 40^2 + 20^2) = sqrt(5600) = 74.83314774 mm; symmetric under the three
180-degree turns about its axes). obj 2 is a cylinder of radius 25 mm standing on its
base, z from 0 to 50 mm (diameter sqrt(50^2 + 50^2) = 70.71067812 mm between opposite
rim points; continuous symmetry about z through the origin, and the 180-degree turn
about x that maps z to 50 - z: translation (0, 0, 50) mm in ``symmetries_discrete``).

Scene 2, camera of LM/LM-O (fx 572.4114, fy 573.57043, cx 325.2611, cy 242.04899, 640x480):

* image 3: gt 0 box A (fully visible), gt 1 cylinder (fully visible), gt 2 box C hidden
  behind the cylinder (visib_fract 0), gt 3 box B (0.796 visible, partly behind the
  cylinder). Targets: obj 1 with inst_count 2 and obj 2 with inst_count 1. BOP's rule
  takes the 2 most visible boxes: A and B, not C.
* image 7: gt 0 box D alone. Target: obj 1, inst_count 1.
* image 9: gt 0 a cylinder behind an unannotated board (visib_fract 0), not a target.
So there are 4 targets: A, B, the cylinder of image 3, and D.

The BOP toolkit (not installable here) rules for results files are written out in
`_parse_like_the_bop_toolkit`.
"""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest

from autosynth.bop import BopDataset
from autosynth.errors import InputError
from autosynth.eval.estimates import method_label
from autosynth.eval.evaluate import evaluate
from autosynth.eval.results_csv import Estimate, read_results_csv, results_file_name, write_results_csv
from autosynth.eval.score import SUMMARY_KEYS
from tests.support.common import run_cli

FX, FY, CX, CY = 572.4114, 573.57043, 325.2611, 242.04899

MODELS_INFO = """{
  "1": {"diameter": 74.83314774, "min_x": -30.0, "min_y": -20.0, "min_z": -10.0,
        "size_x": 60.0, "size_y": 40.0, "size_z": 20.0,
        "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
                                [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1],
                                [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]},
  "2": {"diameter": 70.71067812, "min_x": -25.0, "min_y": -25.0, "min_z": 0.0,
        "size_x": 50.0, "size_y": 50.0, "size_z": 50.0,
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 50, 0, 0, 0, 1]]}
}
"""

SCENE_GT = """{
  "3": [
    {"cam_R_m2c": [0.86689143, -0.5005, 0.0, -0.5005, -0.86689143, 0.0, 0.0, 0.0, -1.0009],
     "cam_t_m2c": [-61.2087341, 19.8371247, 602.5914853], "obj_id": 1},
    {"cam_R_m2c": [0.98480775, -0.17364818, 0.0, -0.17364818, -0.98480775, 0.0, 0.0, 0.0, -1.0],
     "cam_t_m2c": [30.1183211, -25.4406792, 700.2811934], "obj_id": 2},
    {"cam_R_m2c": [0.93969262, 0.34202014, 0.0, 0.34202014, -0.93969262, 0.0, 0.0, 0.0, -1.0],
     "cam_t_m2c": [62.5273168, -52.8162709, 1400.0], "obj_id": 1},
    {"cam_R_m2c": [0.24321035, -0.90767337, 0.34202014, -0.79225564, -0.38932691, -0.46984631,
                   0.55962463, -0.1566959, -0.81379768],
     "cam_t_m2c": [52.4418266, 8.1937702, 800.8846912], "obj_id": 1}
  ],
  "7": [
    {"cam_R_m2c": [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0],
     "cam_t_m2c": [10.5, -5.25, 550.0], "obj_id": 1}
  ],
  "9": [
    {"cam_R_m2c": [0.81915204, 0.57357644, 0.0, 0.57357644, -0.81915204, 0.0, 0.0, 0.0, -1.0],
     "cam_t_m2c": [-20.3318404, 10.9027533, 720.4471293], "obj_id": 2}
  ]
}
"""

SCENE_GT_INFO = """{
  "3": [
    {"bbox_obj": [232, 231, 70, 62], "bbox_visib": [232, 231, 70, 62], "px_count_all": 2284,
     "px_count_valid": 2284, "px_count_visib": 2284, "visib_fract": 1.0},
    {"bbox_obj": [330, 198, 44, 44], "bbox_visib": [330, 198, 44, 44], "px_count_all": 1539,
     "px_count_valid": 1539, "px_count_visib": 1539, "visib_fract": 1.0},
    {"bbox_obj": [337, 209, 29, 24], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 415,
     "px_count_valid": 415, "px_count_visib": 0, "visib_fract": 0.0},
    {"bbox_obj": [343, 223, 40, 51], "bbox_visib": [343, 229, 40, 45], "px_count_all": 1348,
     "px_count_valid": 1348, "px_count_visib": 1073, "visib_fract": 0.796}
  ],
  "7": [
    {"bbox_obj": [305, 216, 64, 42], "bbox_visib": [305, 216, 64, 42], "px_count_all": 2688,
     "px_count_valid": 2688, "px_count_visib": 2688, "visib_fract": 1.0}
  ],
  "9": [
    {"bbox_obj": [287, 231, 43, 42], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 1425,
     "px_count_valid": 1425, "px_count_visib": 0, "visib_fract": 0.0}
  ]
}
"""

_K = "[572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]"
# image 3's world-to-camera rotation carries the same rounding defect as annotation 0
SCENE_CAMERA = f"""{{
  "3": {{"cam_K": {_K}, "cam_R_w2c": [0.86689143, -0.5005, 0.0, -0.5005, -0.86689143, 0.0, 0.0, 0.0, -1.0009],
         "cam_t_w2c": [-12.0396717, 4.0214418, 702.2981645], "depth_scale": 0.1}},
  "7": {{"cam_K": {_K}, "cam_R_w2c": [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0],
         "cam_t_w2c": [0.0, 0.0, 650.0], "depth_scale": 0.1}},
  "9": {{"cam_K": {_K}, "cam_R_w2c": [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0],
         "cam_t_w2c": [0.0, 0.0, 800.0], "depth_scale": 0.1}}
}}
"""

TARGETS = """[
  {"im_id": 3, "inst_count": 2, "obj_id": 1, "scene_id": 2},
  {"im_id": 3, "inst_count": 1, "obj_id": 2, "scene_id": 2},
  {"im_id": 7, "inst_count": 1, "obj_id": 1, "scene_id": 2}
]
"""

CAMERA = """{"cx": 325.2611, "cy": 242.04899, "depth_scale": 0.1, "fx": 572.4114, "fy": 573.57043,
 "height": 480, "width": 640}
"""


def _so3(R):
    U, _, Vt = np.linalg.svd(np.asarray(R, float).reshape(3, 3))
    return U @ Vt


def _pose_m(a):
    """4x4 metres from one scene_gt.json annotation (rotation projected onto SO(3))."""
    T = np.eye(4)
    T[:3, :3] = _so3(a["cam_R_m2c"])
    T[:3, 3] = np.asarray(a["cam_t_m2c"], float) / 1000.0
    return T


def _meshes_mm():
    import trimesh

    box = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
    cyl = trimesh.creation.cylinder(radius=25.0, height=50.0, sections=32)
    cyl.apply_translation([0.0, 0.0, 25.0])
    return {1: box, 2: cyl}


def _write_dataset(root):
    """ROOT/lmo as BOP ships it (see the module docstring); returns the dataset folder."""
    import trimesh
    from PIL import Image

    from autosynth.geometry.render import Camera, render_depth

    d = root / "lmo"
    (d / "models").mkdir(parents=True)
    meshes = _meshes_mm()
    for o, m in meshes.items():
        m.export(d / "models" / f"obj_{o:06d}.ply")
    (d / "models" / "models_info.json").write_text(MODELS_INFO)
    (d / "camera.json").write_text(CAMERA)
    (d / "test_targets_bop19.json").write_text(TARGETS)
    sd = d / "test" / "000002"
    for sub in ("depth", "mask_visib"):
        (sd / sub).mkdir(parents=True)
    (sd / "scene_gt.json").write_text(SCENE_GT)
    (sd / "scene_gt_info.json").write_text(SCENE_GT_INFO)
    (sd / "scene_camera.json").write_text(SCENE_CAMERA)
    cam = Camera(np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]]), 640, 480)
    metres = {o: trimesh.Trimesh(m.vertices * 1e-3, m.faces, process=False) for o, m in meshes.items()}
    wall = trimesh.creation.box(extents=(4.0, 4.0, 0.02))  # background 1.6 m away
    T_wall = np.eye(4)
    T_wall[2, 3] = 1.61
    board = trimesh.creation.box(extents=(0.16, 0.16, 0.02))  # hides the cylinder of image 9
    T_board = np.eye(4)
    T_board[:3, 3] = [-0.0101659, 0.0054514, 0.36]
    gt = json.loads(SCENE_GT)
    for im, anns in gt.items():
        ms = [metres[a["obj_id"]] for a in anns] + [wall] + ([board] if im == "9" else [])
        ps = [_pose_m(a) for a in anns] + [T_wall] + ([T_board] if im == "9" else [])
        depth, ids = render_depth(ms, ps, cam)
        png = np.round(depth / 1e-4).astype(np.uint16)  # depth_scale 0.1: 0.1 mm per unit
        Image.fromarray(png).save(sd / "depth" / f"{int(im):06d}.png")
        for g in range(len(anns)):
            Image.fromarray(((ids == g) * 255).astype(np.uint8)).save(sd / "mask_visib" / f"{int(im):06d}_{g:06d}.png")
    return d


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop_official")
    _write_dataset(root)
    return root


@pytest.fixture
def copy(official, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(official, root)
    return root, root / "lmo" / "test" / "000002"


def _gt_csv(path, root, images=None, targets=None):
    """The official ground truth of the targets, written as a BOP'19 results CSV: the
    numbers copied as they are in scene_gt.json (rounded R, t in mm)."""
    gt = json.loads((root / "lmo/test/000002/scene_gt.json").read_text())
    keep = targets or {("3", 0), ("3", 1), ("3", 3), ("7", 0)}  # A, cylinder, B, D
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    for im, anns in gt.items():
        for g, a in enumerate(anns):
            if (im, g) in keep:
                rows.append(f"2,{im},{a['obj_id']},1.0,{' '.join(map(str, a['cam_R_m2c']))},"
                            f"{' '.join(map(str, a['cam_t_m2c']))},0.25")
    path.write_text("\n".join(rows) + "\n")
    return path


# ---- item 1: rounded rotations are accepted (projected), broken ones refused ----------------

def test_rounded_rotations_are_read_and_projected_onto_so3(official):
    ds = BopDataset(official, "lmo")
    A = ds.scene_gt(2)[3][0]
    R = A.pose[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # by hand: Q diag(s) with s > 0 has the polar factor Q, so the projection is exactly
    # Q = Rx(180) Rz(30) = [[c, -s, 0], [-s, -c, 0], [0, 0, -1]], c = cos 30, s = sin 30
    c, s = math.sqrt(3) / 2, 0.5
    np.testing.assert_allclose(R, [[c, -s, 0], [-s, -c, 0], [0, 0, -1]], atol=2e-8)
    np.testing.assert_allclose(A.pose[:3, 3], [-0.0612087341, 0.0198371247, 0.6025914853], rtol=0, atol=1e-15)
    # cam_R_w2c of image 3 has the same rounding: accepted, projected as well
    T = ds.camera_pose(2, 3)
    np.testing.assert_allclose(T[:3, :3], [[c, -s, 0], [-s, -c, 0], [0, 0, -1]], atol=2e-8)
    np.testing.assert_allclose(T[:3, 3], [-0.0120396717, 0.0040214418, 0.7022981645], atol=1e-15)


def _set_rotation(sd, R, im="3", g=0, key="cam_R_m2c", name="scene_gt.json"):
    j = json.loads((sd / name).read_text())
    if name == "scene_gt.json":
        j[im][g][key] = R
    else:
        j[im][key] = R
    (sd / name).write_text(json.dumps(j))


@pytest.mark.parametrize("R, why", [
    ([1, 0, 0, 0, 1, 0, 0, 0, -1], "det R = -1"),  # a reflection (R R^T = I exactly)
    ([-0.5005, 0.86689143, 0, -0.86689143, -0.5005, 0, 0, 0, -1.0009], "det R = -1"),  # rounded reflection
    ([0.5] * 9, "det R = 0"),  # garbage: singular
    ([2, 0, 0, 0, 1, 0, 0, 0, 1], "max |R R^T - I| = 3"),  # det 2 > 0 but 4 - 1 = 3 off
    # 2 % too long on every axis: 1.02^2 - 1 = 0.0404 > 0.01
    ([1.02, 0, 0, 0, -1.02, 0, 0, 0, -1.02], "max |R R^T - I| = 0.0404"),
])
def test_broken_rotations_are_refused_with_the_place(copy, R, why):
    root, sd = copy
    _set_rotation(sd, R)
    with pytest.raises(InputError) as ei:
        BopDataset(root, "lmo").scene_gt(2)
    msg = str(ei.value)
    assert "scene_gt.json" in msg and "image 3, annotation 0: cam_R_m2c" in msg and why in msg, msg


def test_rotation_within_the_tolerance_is_accepted(copy):
    root, sd = copy
    # 0.4 % too long: 1.004^2 - 1 = 0.008 <= 0.01, projected back to diag(1, -1, -1)
    _set_rotation(sd, [1.004, 0, 0, 0, -1.004, 0, 0, 0, -1.004])
    R = BopDataset(root, "lmo").scene_gt(2)[3][0].pose[:3, :3]
    np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-12)


def test_broken_camera_rotation_is_refused(copy):
    root, sd = copy
    _set_rotation(sd, [1, 0, 0, 0, 1, 0, 0, 0, -1], key="cam_R_w2c", name="scene_camera.json")
    with pytest.raises(InputError) as ei:
        BopDataset(root, "lmo").scene_camera(2)
    assert "scene_camera.json" in str(ei.value) and "image 3: cam_R_w2c" in str(ei.value)


def test_reflection_exits_2_naming_the_place(copy, tmp_path):
    root, sd = copy
    _set_rotation(sd, [1, 0, 0, 0, 1, 0, 0, 0, -1], g=3)
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", "icp", "--bop-root", str(root), "--dataset", "lmo",
                "--out", str(out), "--no-progress")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "scene_gt.json" in r.stderr and "image 3, annotation 3: cam_R_m2c" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


# ---- targets, visibility, depth ----------------------------------------------------------

def test_targets_are_the_inst_count_most_visible(official):
    ds = BopDataset(official, "lmo")
    assert ds.targets == [(2, 3, 1, 2), (2, 3, 2, 1), (2, 7, 1, 1)]
    # image 3: boxes A (visib 1.0, gt 0), C (0.0, gt 2), B (0.796, gt 3); inst_count 2 -> A and B
    assert [g.gt_id for g in ds.target_gts(2, 3)] == [0, 1, 3]
    assert [g.visib_fract for g in ds.scene_gt(2)[3]] == [1.0, 1.0, 0.0, 0.796]
    assert len(ds) == 4
    obs = {(i.im_id, i.gt_id): len(i.observed) for i in BopDataset(official, "lmo", max_observed=0)}
    # every pixel of a fully visible instance has depth: the counts of scene_gt_info.json
    assert obs[(3, 0)] == 2284 and obs[(7, 0)] == 2688 and obs[(3, 1)] == 1539
    assert 0.7 * 1073 < obs[(3, 3)] <= 1073  # B: its visible pixels minus the depth-outlier cut


def test_depth_scale_is_applied(official):
    ds = BopDataset(official, "lmo")
    depth = ds.depth(2, 3)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    # by hand: box A's top face (model z = +10 mm) faces the camera (R maps z to -z), so the
    # ray through the projection of its centre meets it at Z = 602.5914853 - 10 = 592.5914853
    # mm; stored as round(5925.914853) = 5926 units of 0.1 mm -> 0.5926 m
    u = FX * -61.2087341 / 602.5914853 + CX  # 267.12
    v = FY * 19.8371247 / 602.5914853 + CY  # 260.93
    assert depth[round(v), round(u)] == pytest.approx(0.5926, abs=1e-7)
    # the background wall at 1.61 - 0.01 = 1.6 m: 16000 units
    assert depth[5, 5] == pytest.approx(1.6, abs=1e-6)


@pytest.mark.parametrize("mode", ["L", "RGB"])
def test_8bit_or_colour_depth_is_refused(copy, mode):
    """An 8-bit depth PNG used to be read as depth (values 0..255 x depth_scale) and scored."""
    from PIL import Image

    root, sd = copy
    p = sd / "depth" / "000007.png"
    a = np.asarray(Image.open(p))
    Image.fromarray((a // 256).astype(np.uint8)).convert(mode).save(p)
    with pytest.raises(InputError) as ei:
        BopDataset(root, "lmo").depth(2, 7)
    assert "000007.png" in str(ei.value) and "16-bit" in str(ei.value)


def test_8bit_depth_exits_2(copy, tmp_path):
    from PIL import Image

    root, sd = copy
    p = sd / "depth" / "000003.png"
    Image.fromarray((np.asarray(Image.open(p)) // 256).astype(np.uint8)).save(p)
    gt = _gt_csv(tmp_path / "gt.csv", root)
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", f"file:{gt}", "--bop-root", str(root),
                "--dataset", "lmo", "--out", str(out), "--no-progress")
    assert r.returncode == 2 and "000003.png" in r.stderr and "8-bit" in r.stderr, r.stderr
    assert not out.exists()


# ---- annotated objects without a model: an error, not a silent drop ------------------------

def test_obj_id_without_model_is_an_error(copy):
    """Was: the annotation was dropped silently (n 4 -> 3 here)."""
    root, sd = copy
    j = json.loads((sd / "scene_gt.json").read_text())
    j["3"][3]["obj_id"] = 99
    (sd / "scene_gt.json").write_text(json.dumps(j))
    with pytest.raises(InputError) as ei:
        len(BopDataset(root, "lmo"))
    msg = str(ei.value)
    assert "scene_gt.json" in msg and "image 3, annotation 3" in msg and "obj_id 99" in msg
    assert "models_info.json" in msg


def test_obj_id_with_info_but_no_mesh_is_an_error(copy):
    root, sd = copy
    info = json.loads((root / "lmo/models/models_info.json").read_text())
    info["3"] = dict(info["1"])
    (root / "lmo/models/models_info.json").write_text(json.dumps(info))
    j = json.loads((sd / "scene_gt.json").read_text())
    j["9"][0]["obj_id"] = 3  # not a target image: still refused, BOP ships every model
    (sd / "scene_gt.json").write_text(json.dumps(j))
    with pytest.raises(InputError) as ei:
        BopDataset(root, "lmo").scene_gt(2)
    assert "image 9, annotation 0: obj_id 3" in str(ei.value) and "obj_000003.ply not found" in str(ei.value)


@pytest.mark.parametrize("case", ["too_many", "duplicate"])
def test_inconsistent_targets_are_errors(copy, case):
    root, _ = copy
    t = json.loads(TARGETS)
    if case == "too_many":
        t[2]["inst_count"] = 2  # image 7 annotates one box
    else:
        t.append(dict(t[0]))
    (root / "lmo/test_targets_bop19.json").write_text(json.dumps(t))
    with pytest.raises(InputError) as ei:
        len(BopDataset(root, "lmo"))
    assert "test_targets_bop19.json" in str(ei.value)
    assert ("inst_count 2" if case == "too_many" else "listed twice") in str(ei.value)


# ---- acceptance: ground truth scores as exact; hand-worked partial scores ------------------

@pytest.mark.slow
def test_official_ground_truth_as_results_csv_scores_one(official, tmp_path):
    gt = _gt_csv(tmp_path / "my_gt_poses.csv", official)
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", f"file:{gt}", "--method", "icp",
                "--bop-root", str(official), "--dataset", "lmo", "--split", "test", "--out", str(out),
                "--no-progress", "--set", "eval.icp.icp_iterations=10")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    g = s[f"file:{gt}"]
    assert g["n"] == 4 and s["icp"]["n"] == 4
    for k in SUMMARY_KEYS:
        assert g[k] == pytest.approx(1.0, abs=1e-12), k
    # item 3: both results files as the BOP toolkit reads them
    names = sorted(p.name for p in (out / "results").iterdir())
    assert names == ["file-my-gt-poses_lmo-test.csv", "icp_lmo-test.csv"]
    back = _parse_like_the_bop_toolkit(out / "results" / "file-my-gt-poses_lmo-test.csv",
                                       root=official, expect=("file-my-gt-poses", "lmo", "test", None))
    assert len(back) == 4
    gt_json = json.loads((official / "lmo/test/000002/scene_gt.json").read_text())
    for e in back:  # R projected onto SO(3) (<= 1e-3 from the rounded one), t in mm as in scene_gt.json
        a = next(a for a in gt_json[str(e["im_id"])] if a["obj_id"] == e["obj_id"]
                 and np.allclose(a["cam_t_m2c"], e["t"].ravel(), atol=1e-5))
        np.testing.assert_allclose(e["R"], _so3(a["cam_R_m2c"]), atol=1e-8)
    icp = _parse_like_the_bop_toolkit(out / "results" / "icp_lmo-test.csv", root=official,
                                      expect=("icp", "lmo", "test", None))
    assert len(icp) == 4 and len({e["im_id"] for e in icp}) == 2
    assert all(e["time"] > 0 for e in icp)  # measured, one value per image (3 estimates in image 3)


def _hand_worked_estimates(root):
    gt = json.loads((root / "lmo/test/000002/scene_gt.json").read_text())
    A, cyl, B = (_pose_m(gt["3"][g]) for g in (0, 1, 3))
    A_est = A.copy()
    A_est[0, 3] += 0.015  # 15 mm along camera x
    S_z = np.diag([-1.0, -1.0, 1.0, 1.0])  # box symmetry: 180 deg about its z
    Rz90 = np.eye(4)
    Rz90[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # about the cylinder's axis
    return [
        Estimate(2, 3, 1, 0.9, A_est, 0.5),
        Estimate(2, 3, 1, 0.8, B @ S_z, 0.5),
        Estimate(2, 3, 1, 0.1, A.copy(), 0.5),  # exact, but third of obj 1: beyond inst_count 2
        Estimate(2, 3, 2, 0.7, cyl @ Rz90, 0.5),
        # no estimate for box D of image 7
    ]


def test_hand_worked_recalls(official, tmp_path):
    csv_path = write_results_csv(tmp_path / "hand.csv", _hand_worked_estimates(official))
    m = evaluate([f"file:{csv_path}"], official, "lmo")[f"file:{csv_path}"]
    assert m["n"] == 4
    # rotation: A 0 deg (ok), B 180 deg (the symmetry), cylinder 90 deg, D missing -> 1/4
    assert m["R@5deg"] == m["R@10deg"] == m["R@20deg"] == 0.25
    # translation: A 1.5 cm, B and cylinder 0, D missing -> 2/4 below 1 cm, 3/4 below 2 and 5 cm
    assert (m["t@1cm"], m["t@2cm"], m["t@5cm"]) == (0.5, 0.75, 0.75)
    # ADD-S (both objects have symmetries): A 15 mm > 0.1 d = 7.48 mm (each vertex's nearest
    # shifted vertex is its own copy, 15 mm away); B and the cylinder 0 (vertices map onto
    # vertices: 90 deg is 8 of the 32 sections) -> 2/4
    assert m["ADD@0.1d"] == 0.5
    # MSSD / d: A 15 / 74.83314774 = 0.2004 -> correct at 0.25 .. 0.5 (6 of 10); B 0 (10 of 10);
    # cylinder: BOP discretises the continuous symmetry into ceil(pi / 0.01) = 315 steps, the
    # nearest to 90 deg is 79 steps (90.2857 deg), off by pi/630 rad: the rim (r = 25 mm)
    # moves 2 * 25 * sin(pi/1260) = 0.1247 mm = 0.0018 d (10 of 10); D 0.
    # The exact estimate of A scored 0.1 is the third of obj 1 in image 3: not among the
    # inst_count = 2 best, so it does not rescue A at 0.05 .. 0.2. AR = (6 + 10 + 10 + 0) / 40
    assert m["AR_MSSD"] == pytest.approx(26 / 40, abs=1e-12)
    # MSPD: A's points move by fx * 15 mm / Z in u only; the largest at the nearest
    # vertices, Z = 602.5914853 - 10 mm: 572.4114 * 15 / 592.5914853 = 14.489 px -> correct
    # at 15 .. 50 px (8 of 10); B 0 and the cylinder < 572.4114 * 0.1247 / 650 = 0.11 px (10 of
    # 10 each); D 0. Image width 640: no rescaling. AR = (8 + 10 + 10 + 0) / 40
    assert m["AR_MSPD"] == pytest.approx(28 / 40, abs=1e-12)
    # VSD: B and the cylinder render exactly as their ground truth (error 0 at every tau and
    # threshold: 2 x 100 of the 4 x 100 (tau, threshold) pairs). A: only its top face is seen
    # (its z axis is the optical axis), a 60 x 40 mm rectangle at Z = 592.6 mm, i.e.
    # 57.95 x 38.7 px turned by 30 deg. The 14.49 px shift along u is 12.55 px along the long
    # side and 7.24 px along the short one: the two rectangles overlap on
    # (1 - 12.55/57.95)(1 - 7.24/38.7) = 0.637 of one, the union is 2 - 0.637 = 1.363, and
    # the intersection's distances agree (same plane), so VSD = (1.363 - 0.637)/1.363 = 0.53
    # at every tau: above the largest threshold 0.5, never correct. D 0. AR_VSD = 200/400.
    assert m["AR_VSD"] == pytest.approx(0.5, abs=1e-12)
    assert m["AR"] == pytest.approx((0.5 + 26 / 40 + 28 / 40) / 3, abs=1e-12)


def test_listed_image_with_only_invisible_instances(copy, tmp_path):
    """BOP counts a listed target even when its annotation is fully occluded (the toolkit
    takes the inst_count most visible annotations, here one with visib_fract 0). No pose can
    pass VSD for it (both visible masks are empty: error 1); MSSD and MSPD are met.
    By hand, with the ground truth of all 5 targets: VSD 4/5, MSSD 1, MSPD 1, AR 14/15."""
    root, _ = copy
    t = json.loads(TARGETS) + [{"im_id": 9, "inst_count": 1, "obj_id": 2, "scene_id": 2}]
    (root / "lmo/test_targets_bop19.json").write_text(json.dumps(t))
    ds = BopDataset(root, "lmo")
    assert len(ds) == 5 and [g.gt_id for g in ds.target_gts(2, 9)] == [0]
    assert len(ds.instance(2, 9, ds.target_gts(2, 9)[0]).observed) == 0
    gt = _gt_csv(tmp_path / "gt.csv", root, targets={("3", 0), ("3", 1), ("3", 3), ("7", 0), ("9", 0)})
    m = evaluate([f"file:{gt}"], root, "lmo")[f"file:{gt}"]
    assert m["n"] == 5
    assert m["AR_VSD"] == pytest.approx(4 / 5) and m["AR_MSSD"] == 1.0 and m["AR_MSPD"] == 1.0
    assert m["AR"] == pytest.approx(14 / 15)
    assert m["R@5deg"] == 1.0 and m["ADD@0.1d"] == 1.0


# ---- item 4: missing masks ---------------------------------------------------------------

def test_missing_masks_folder_is_an_error_naming_it(copy, tmp_path):
    root, sd = copy
    shutil.rmtree(sd / "mask_visib")
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", "icp", "--bop-root", str(root), "--dataset", "lmo",
                "--out", str(out), "--no-progress")
    assert r.returncode == 2, r.stderr
    assert "000002/mask_visib" in r.stderr and "eval.masks=render" in r.stderr
    assert not out.exists()


def test_one_missing_mask_is_an_error_naming_it(copy):
    root, sd = copy
    (sd / "mask_visib" / "000003_000003.png").unlink()
    ds = BopDataset(root, "lmo")
    with pytest.raises(InputError) as ei:
        list(ds)
    assert "000003_000003.png" in str(ei.value) and "eval.masks=render" in str(ei.value)


def test_rendered_masks_match_the_shipped_ones(official):
    """masks=render: BOP's z-buffer test (model distance at most 15 mm behind the measured
    one, or no depth). Here every occluder is more than 15 mm in front, so the rendered masks
    are the z-buffer masks of the scene, pixel for pixel, also for the hidden box C (empty)."""
    f = BopDataset(official, "lmo")
    r = BopDataset(official, "lmo", masks="render")
    for im, gts in f.scene_gt(2).items():
        for g in gts:
            a, b = f.mask_visib(2, im, g.gt_id), r.mask_visib(2, im, g.gt_id)
            assert (a != b).sum() == 0, (im, g.gt_id, int(a.sum()), int(b.sum()))
    with pytest.raises(InputError):
        BopDataset(official, "lmo", masks="guess")


@pytest.mark.slow
def test_evaluate_with_rendered_masks_end_to_end(copy, tmp_path):
    root, sd = copy
    shutil.rmtree(sd / "mask_visib")
    gt = _gt_csv(tmp_path / "gt.csv", root)
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", "icp", "--method", f"file:{gt}", "--bop-root",
                str(root), "--dataset", "lmo", "--out", str(out), "--no-progress", "--set", "eval.masks=render",
                "--set", "eval.icp.icp_iterations=10")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["icp"]["n"] == 4 and s[f"file:{gt}"]["AR"] == pytest.approx(1.0)
    assert s["icp"]["provenance"]["eval_config"]["masks"] == "render"


# ---- item 3: results files the BOP toolkit accepts ----------------------------------------

def _parse_like_the_bop_toolkit(path, root=None, expect=None):
    """The rules of bop_toolkit (inout.load_bop_results, eval_bop19_pose.py, eval_calc_scores.py),
    written out because the toolkit is not installable here.

    1. Name: ``os.path.splitext(basename)[0].split('_')`` gives [METHOD, DATASET-SPLIT[-TYPE]]
       (so no ``_`` in METHOD); the second part split at ``-`` gives DATASET, SPLIT and an
       optional split TYPE; the split folder is ``SPLIT`` or ``SPLIT_TYPE``.
    2. Line 1 is the header ``scene_id,im_id,obj_id,score,R,t,time``.
    3. Every other line splits at ``,`` into exactly 7 fields: int, int, int, float, R as
       9 space-separated floats reshaped row-major to 3x3, t as 3 space-separated floats
       reshaped to 3x1 (mm), float time.
    4. ``time``: either some estimate has time < 0 (no times), or all estimates of one
       (scene, image) have times within 0.001 s of each other (else ValueError).
    """
    import os

    name = os.path.splitext(os.path.basename(path))[0]
    parts = name.split("_")
    assert len(parts) == 2, f"{name}: METHOD_DATASET-SPLIT needs exactly one '_'"
    method, rest = parts
    info = rest.split("-")
    assert 2 <= len(info) <= 3, rest
    dataset, split = info[0], info[1]
    split_type = info[2] if len(info) > 2 else None
    if expect is not None:
        assert (method, dataset, split, split_type) == expect
    if root is not None:
        assert (root / dataset / (f"{split}_{split_type}" if split_type else split)).is_dir()
    lines = open(path).read().splitlines(keepends=True)
    assert "scene_id,im_id,obj_id,score,R,t,time" in lines[0]
    out = []
    for line in lines[1:]:
        elems = line.split(",")
        assert len(elems) == 7, line
        out.append({"scene_id": int(elems[0]), "im_id": int(elems[1]), "obj_id": int(elems[2]),
                    "score": float(elems[3]),
                    "R": np.array(list(map(float, elems[4].split())), np.float64).reshape((3, 3)),
                    "t": np.array(list(map(float, elems[5].split())), np.float64).reshape((3, 1)),
                    "time": float(elems[6])})
    times = {}
    if all(e["time"] >= 0 for e in out):
        for e in out:
            k = (e["scene_id"], e["im_id"])
            if k in times and abs(times[k] - e["time"]) > 0.001:
                raise ValueError(f"The running time for scene {k[0]} and image {k[1]} is not the same "
                                 "for all estimates.")
            times.setdefault(k, e["time"])
    return out


@pytest.mark.parametrize("spec, label", [
    ("bpnet:runs/my_run/models/bpnet-searched_v2/", "bpnet-searched-v2"),  # the net named once
    ("idam:runs/demo/models/idam-searched", "idam-searched"),
    ("idam:runs/demo/models/bpnet-searched", "idam-bpnet-searched"),  # another net's name stays
    ("bpnet:runs/bpnetx", "bpnet-bpnetx"),  # not the name followed by "-": unchanged
    ("idam:runs/x/best_model.pt", "idam-best-model"),
    ("file:out/poses.final_v3.csv", "file-poses-final-v3"),
    ("icp", "icp"),
])
def test_method_labels_have_no_underscore(spec, label):
    assert method_label(spec) == label
    name = results_file_name(method_label(spec), "lmo", "test")
    assert name == f"{label}_lmo-test.csv" and name[:-4].count("_") == 1


def test_results_file_name_rules():
    assert results_file_name("icp", "lmo", "test") == "icp_lmo-test.csv"
    assert results_file_name("my_method", "tless", "test_primesense") == "my-method_tless-test-primesense.csv"
    assert results_file_name("a.b", "my_data-set", "test") == "a-b_mydataset-test.csv"


@pytest.mark.slow
def test_split_with_a_type_end_to_end(official, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(official, root)
    (root / "lmo" / "test").rename(root / "lmo" / "test_primesense")
    gt = _gt_csv(tmp_path / "my_gt.csv", official)
    out = tmp_path / "rep"
    s = evaluate([f"file:{gt}"], root, "lmo", "test_primesense", out=out)
    assert s[f"file:{gt}"]["AR"] == pytest.approx(1.0)
    [p] = list((out / "results").iterdir())
    assert p.name == "file-my-gt_lmo-test-primesense.csv"
    _parse_like_the_bop_toolkit(p, root=root, expect=("file-my-gt", "lmo", "test", "primesense"))


def test_time_is_one_value_per_image(tmp_path):
    T = np.eye(4)
    T[2, 3] = 0.5
    ests = [Estimate(1, 0, 1, 0.9, T, 0.25), Estimate(1, 0, 2, 0.8, T, 0.25),
            Estimate(1, 1, 1, 0.9, T, 0.10), Estimate(1, 1, 2, 0.7, T, 0.30)]  # image 1 disagrees
    p = write_results_csv(tmp_path / "m_lmo-test.csv", ests)
    back = _parse_like_the_bop_toolkit(p)  # would raise on image 1 if written as given
    assert [e["time"] for e in back] == [0.25, 0.25, -1.0, -1.0]
    # the rule the parser checks is real: times 0.1 and 0.3 in one image are refused
    # (the toolkit only checks when every time is known, >= 0)
    bad = tmp_path / "m_lmo-test.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1\n"
                   "1,2,2,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.3\n")
    with pytest.raises(ValueError, match="not the same"):
        _parse_like_the_bop_toolkit(bad)


def test_results_csv_accepts_bop_rounding_and_refuses_broken_rotations(tmp_path):
    head = "scene_id,im_id,obj_id,score,R,t,time\n"
    ok = tmp_path / "ok.csv"
    ok.write_text(head + "2,3,1,1.0,0.86689143 -0.5005 0.0 -0.5005 -0.86689143 0.0 0.0 0.0 -1.0009,"
                  "-61.2087341 19.8371247 602.5914853,0.25\n")
    [e] = read_results_csv(ok)
    c, s = math.sqrt(3) / 2, 0.5
    np.testing.assert_allclose(e.pose[:3, :3], [[c, -s, 0], [-s, -c, 0], [0, 0, -1]], atol=2e-8)
    np.testing.assert_allclose(e.pose[:3, 3], [-0.0612087341, 0.0198371247, 0.6025914853], atol=1e-15)
    for R, why in (("1 0 0 0 1 0 0 0 -1", "det R = -1"), ("2 0 0 0 1 0 0 0 1", "max |R R^T - I| = 3")):
        bad = tmp_path / "bad.csv"
        bad.write_text(head + "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,0.25\n" + f"2,3,1,1.0,{R},0 0 500,0.25\n")
        with pytest.raises(InputError) as ei:
            read_results_csv(bad)
        assert "bad.csv" in str(ei.value) and "line 3: R" in str(ei.value) and why in str(ei.value)


def test_written_results_read_back_identically(official, tmp_path):
    """Rounded rotations through write -> read: the same scores (the CSV keeps 9 digits)."""
    ests = _hand_worked_estimates(official)
    p = write_results_csv(tmp_path / "x.csv", ests)
    back = read_results_csv(p)
    for a, b in zip(ests, back):
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-8)
    with open(p) as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["t"].split()[2].startswith("602.591485")  # mm
