"""ppf-opencv: OpenCV's PPF3DDetector + ICP behind the registry (optional extra `opencv`)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from autosynth.errors import InputError
from autosynth.eval.metrics import pose_errors
from autosynth.registration import base as B
from autosynth.registration import get_method
from tests.support.cases import make_case, success


def _has_opencv_ppf() -> bool:
    try:
        import cv2
    except ImportError:
        return False
    return hasattr(cv2, "ppf_match_3d")


needs_cv = pytest.mark.skipif(not _has_opencv_ppf(), reason="optional extra `opencv` not installed")


def test_missing_extra_names_it(monkeypatch):
    # an absent package: importing cv2 fails (sys.modules entry None), as after uninstalling
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(InputError, match=r"autosynth\[opencv\].*opencv-contrib-python-headless"):
        get_method("ppf-opencv")


def test_registered_lazily():
    assert "ppf-opencv" in B.available_methods()


@needs_cv
def test_depth_view_recovers_the_pose():
    case = make_case(2, "render", source_points=1500, target_points=1500)
    res = get_method("ppf-opencv").register(case.source, case.target)
    assert not res.failed, res.info
    r, t = pose_errors(res.pose, case.T)
    assert r < 5.0 and t < 0.03 * case.diameter, (r, t)
    assert set(res.timings) >= {"model", "scene", "vote", "refine"}
    assert res.info["target_normals"] == "camera"


@needs_cv
def test_trained_model_is_reused_for_the_same_model(monkeypatch):
    """OpenCV's detector is trained (PPF3DDetector built, trainModel run) once per model
    cloud: again for the same model gives the same pose without training, another model
    trains its own (counted by wrapping the OpenCV class the method builds)."""
    import cv2

    built = []
    real = cv2.ppf_match_3d.PPF3DDetector

    def counting(*args):
        built.append(args)
        return real(*args)

    monkeypatch.setattr(cv2.ppf_match_3d, "PPF3DDetector", counting)
    case = make_case(1, "full", source_points=800, target_points=800)
    m = get_method("ppf-opencv", icp=False)
    a = m.register(case.source, case.target)
    b = m.register(case.source, case.target)
    assert len(built) == 1, built
    np.testing.assert_array_equal(a.pose, b.pose)
    other = make_case(3, "full", source_points=800, target_points=800)
    c = m.register(other.source, other.target)
    assert len(built) == 2, built
    assert pose_errors(c.pose, other.T)[0] < 10.0  # its own model, not the first one's
    assert len(built) == 2 and m.register(case.source, case.target).pose.tobytes() == a.pose.tobytes()


@needs_cv
def test_bad_input_and_parameters():
    m = get_method("ppf-opencv")
    good = make_case(0, "full", source_points=300, target_points=300)
    bad = good.target.copy()
    bad[0, 0] = np.inf
    with pytest.raises(InputError, match="NaN or infinite"):
        m.register(good.source, bad)
    plane = np.c_[np.random.default_rng(0).uniform(size=(300, 2)), np.zeros(300)]
    res = m.register(plane, plane)
    assert res.failed and "planar" in res.info["reason"]
    with pytest.raises(InputError, match="unknown ppf-opencv parameter"):
        get_method("ppf-opencv", cluster_angle_deg=10)
    with pytest.raises(InputError, match="angle_bins"):
        get_method("ppf-opencv", angle_bins=2)
    with pytest.raises(InputError, match="takes no argument"):
        get_method("ppf-opencv:x")


@needs_cv
def test_register_cli(tmp_path):
    import trimesh

    from tests.support.common import run_cli

    case = make_case(2, "render", source_points=1500, target_points=1500)
    src, tgt = tmp_path / "src.ply", tmp_path / "tgt.ply"
    trimesh.PointCloud(case.source).export(src)
    trimesh.PointCloud(case.target).export(tgt)
    r = run_cli("register", "--method", "ppf-opencv", "--source", str(src), "--target", str(tgt))
    assert r.returncode == 0, r.stderr
    pose = np.array([[float(v) for v in line.split()] for line in r.stdout.strip().splitlines()[-4:]])
    assert success(pose, case, max_deg=5.0, max_rel_t=0.03)
