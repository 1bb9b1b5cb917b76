"""Published results files that score (issue 25): the BOP toolkit's rules for a BOP'19
results CSV, one hand-built fixture each, and the BOP reader's silent defaults.

Fixtures follow the BOP'19 results format (``scene_id,im_id,obj_id,score,R,t,time``; R 9
space-separated row-major values, t in mm, time in seconds per image, -1 = unknown),
rounded as real files are (R to 8 digits, t to 4-7 decimals of a mm). Failed estimates
are written ``nan nan nan`` as t, as the BPNet authors' LM-O results file writes them.
"""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from autosynth.bop import BopDataset
from autosynth.errors import InputError
from autosynth.eval.evaluate import evaluate
from autosynth.eval.results_csv import read_results_csv

HEAD = "scene_id,im_id,obj_id,score,R,t,time\n"
# a rotation of 30 deg about z, rounded to 8 digits as BOP files round it
R30 = "0.86602540 -0.50000000 0.00000000 0.50000000 0.86602540 0.00000000 0.00000000 0.00000000 1.00000000"
IDENT = "1 0 0 0 1 0 0 0 1"


def _write(path, text, bom=False):
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    return path


def test_non_finite_estimates_are_misses_with_one_warning(tmp_path):
    """Old code refused the whole file ("line 3: non-finite R, t or score")."""
    p = _write(tmp_path / "bpnet_lmo-test.csv", HEAD
               + f"2,3,1,0.9731,{R30},-61.2087 19.8371 602.5915,0.412\n"
               + f"2,3,5,0.0000,{IDENT},nan nan nan,0.412\n"  # a failed estimate, as published
               + f"2,3,6,nan,{R30},30.1183 -25.4407 700.2812,0.412\n"  # score unknown
               + f"2,7,1,0.8812,{R30},10.5000 -5.2500 550.0000,0.377\n")
    with pytest.warns(UserWarning) as rec:
        est = read_results_csv(p)
    msgs = [str(w.message) for w in rec if "non-finite" in str(w.message)]
    assert len(msgs) == 1 and "2 row(s)" in msgs[0] and "line 3" in msgs[0] and "bpnet_lmo-test.csv" in msgs[0]
    assert [(e.scene_id, e.im_id, e.obj_id, e.line) for e in est] == [(2, 3, 1, 2), (2, 7, 1, 5)]
    np.testing.assert_allclose(est[0].pose[:3, 3], [-0.0612087, 0.0198371, 0.6025915], atol=1e-12)  # mm -> m
    c = np.sqrt(3) / 2
    np.testing.assert_allclose(est[1].pose[:3, :3], [[c, -0.5, 0], [0.5, c, 0], [0, 0, 1]], atol=1e-8)


def test_a_byte_order_mark_is_accepted(tmp_path):
    """Old code: "must start with the header" (the BOM was read as part of 'scene_id')."""
    body = HEAD + f"1,4,8,0.5,{R30},12.0 -3.5 800.25,-1\n"
    with_bom = read_results_csv(_write(tmp_path / "a.csv", body, bom=True))
    plain = read_results_csv(_write(tmp_path / "b.csv", body))
    assert len(with_bom) == 1 and with_bom[0].obj_id == 8 and with_bom[0].time == -1.0
    np.testing.assert_array_equal(with_bom[0].pose, plain[0].pose)


def test_times_of_one_image_must_agree(tmp_path):
    """Old code accepted 0.412 and 0.500 for one image; the toolkit refuses the file."""
    p = _write(tmp_path / "m_lmo-test.csv", HEAD
               + f"2,3,1,0.9,{R30},0 0 600,0.412\n"
               + f"2,7,1,0.9,{R30},0 0 600,0.100\n"
               + f"2,3,2,0.8,{R30},0 0 700,0.500\n")
    with pytest.raises(InputError) as ei:
        read_results_csv(p)
    msg = str(ei.value)
    assert "m_lmo-test.csv" in msg and "line 4" in msg and "line 2" in msg and "image 3" in msg
    # within 1 ms they agree (0.4120 vs 0.4125: rounding of the same value)
    ok = _write(tmp_path / "ok.csv", HEAD + f"2,3,1,0.9,{R30},0 0 600,0.4120\n" + f"2,3,2,0.8,{R30},0 0 700,0.4125\n")
    assert len(read_results_csv(ok)) == 2
    # any negative time = no times known: the toolkit checks nothing, nor does the reader
    unk = _write(tmp_path / "unk.csv", HEAD + f"2,3,1,0.9,{R30},0 0 600,-1\n" + f"2,3,2,0.8,{R30},0 0 700,0.5\n")
    assert len(read_results_csv(unk)) == 2


@pytest.fixture
def bop_copy(bop_scenes, tmp_path):
    root = tmp_path / "bop"
    shutil.copytree(bop_scenes, root)
    return root


def _gt_rows(root):
    """The ground truth of every target instance of the rendered LM-O scene as results rows
    (R to 8 digits, t to 4 decimals of a mm, one time per image)."""
    targets = json.loads((root / "lmo/test_targets_bop19.json").read_text())
    rows = []
    for t in targets:
        sd = root / "lmo/test" / f"{t['scene_id']:06d}"
        gts = [a for a in json.loads((sd / "scene_gt.json").read_text())[str(t["im_id"])] if a["obj_id"] == t["obj_id"]]
        for a in gts[: t["inst_count"]]:
            R = " ".join(f"{v:.8f}" for v in a["cam_R_m2c"])
            tt = " ".join(f"{v:.4f}" for v in a["cam_t_m2c"])
            rows.append((t["scene_id"], t["im_id"], t["obj_id"], R, tt))
    return rows


def test_nan_rows_score_as_misses_end_to_end(bop_copy, tmp_path):
    """The ground truth of every target, with the first instance's t written nan nan nan
    (failed): every other instance is exact, so each recall is (n - 1) / n (by hand)."""
    rows = _gt_rows(bop_copy)
    n = len(rows)
    assert n >= 2
    lines = [HEAD.strip()]
    for k, (s, im, o, R, t) in enumerate(rows):
        lines.append(f"{s},{im},{o},1.0,{R},{'nan nan nan' if k == 0 else t},0.25")
    p = _write(tmp_path / "gt_lmo-test.csv", "\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match=r"1 row\(s\) with non-finite R, t or score.*line 2"):
        m = evaluate([f"file:{p}"], bop_copy, "lmo")[f"file:{p}"]
    assert m["n"] == n
    for k in ("R@5deg", "t@1cm", "AR_MSSD", "AR_MSPD"):
        assert m[k] == pytest.approx((n - 1) / n, abs=1e-9), k


def test_rows_of_unknown_objects_are_reported(bop_copy, tmp_path):
    """Old code dropped them without a word; now one warning with the count, the ids and the first line."""
    rows = _gt_rows(bop_copy)
    s, im, o, R, t = rows[0]
    p = _write(tmp_path / "x_lmo-test.csv", HEAD + f"{s},{im},{o},1.0,{R},{t},0.25\n"
               + f"{s},{im},99,0.5,{R},{t},0.25\n" + f"{s},{im},98,0.4,{R},{t},0.25\n")
    with pytest.warns(UserWarning) as rec:
        evaluate([f"file:{p}"], bop_copy, "lmo", max_instances=1)
    msgs = [str(w.message) for w in rec if "does not have" in str(w.message)]
    assert len(msgs) == 1 and "2 row(s)" in msgs[0] and "98, 99" in msgs[0] and "line 3" in msgs[0], msgs


def test_scene_camera_without_depth_scale_is_refused(bop_copy):
    """Old code read the depth with a silent depth_scale of 1.0 (10 x too far for a 0.1 mm file)."""
    sd = bop_copy / "lmo/test/000001"
    cams = json.loads((sd / "scene_camera.json").read_text())
    first = sorted(cams, key=int)[0]
    del cams[first]["depth_scale"]
    (sd / "scene_camera.json").write_text(json.dumps(cams))
    ds = BopDataset(bop_copy, "lmo")
    with pytest.raises(InputError) as ei:
        ds.depth(1, int(first))
    assert "scene_camera.json" in str(ei.value) and "depth_scale" in str(ei.value) and f"image {first}" in str(ei.value)


def test_targets_of_a_missing_scene_folder_are_refused(bop_copy):
    """Old code dropped those targets silently (a missing image of an existing scene was
    already an error)."""
    p = bop_copy / "lmo/test_targets_bop19.json"
    t = json.loads(p.read_text())
    t.append({"im_id": 0, "inst_count": 1, "obj_id": t[0]["obj_id"], "scene_id": 48})
    p.write_text(json.dumps(t))
    with pytest.raises(InputError) as ei:
        len(BopDataset(bop_copy, "lmo").targets)
    assert "test_targets_bop19.json" in str(ei.value) and "scene 48" in str(ei.value) and "000048" in str(ei.value)


def test_no_warning_for_a_clean_file(tmp_path):
    p = _write(tmp_path / "c.csv", HEAD + f"2,3,1,0.9,{R30},0 0 600,0.25\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_results_csv(p)) == 1
