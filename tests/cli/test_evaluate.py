"""`autosynth render-bop` and `autosynth evaluate` through the real console entry point."""

import csv
import json

import numpy as np
import pytest
from PIL import Image

from autosynth.eval.score import SUMMARY_KEYS
from tests.support.common import DATA, run_cli, run_here


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_bop")
    r = run_cli("render-bop", "--preset", "smoke", "--out", str(root), "--models",
                str(DATA / "bop_lmo" / "models"),
                "--scenes", "1", "--images-per-scene", "1", "--seed", "1")
    assert r.returncode == 0, r.stderr
    assert (root / "lmo" / "test_targets_bop19.json").exists()
    return root


def _gt_csv(root, path):
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    gt = json.loads((root / "lmo/test/000001/scene_gt.json").read_text())
    for im, lst in gt.items():
        for g in lst:
            rows.append(f"1,{im},{g['obj_id']},1,{' '.join(map(str, g['cam_R_m2c']))},"
                        f"{' '.join(map(str, g['cam_t_m2c']))},0.1")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_evaluate_writes_the_report(rendered, tmp_path):
    gt = _gt_csv(rendered, tmp_path / "gt.csv")
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", "icp", "--method", f"file:{gt}",
                "--bop-root", str(rendered), "--dataset", "lmo", "--split", "test", "--out", str(out),
                "--no-progress", "--set", "eval.icp.icp_iterations=20")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"icp", f"file:{gt}"}
    assert s[f"file:{gt}"]["label"] == "file-gt"
    for m in s.values():
        assert {"n", *SUMMARY_KEYS} <= set(m)
    # the ground truth itself: every recall is exactly 1 (VSD included: same rendering)
    assert {k: s[f"file:{gt}"][k] for k in SUMMARY_KEYS} == pytest.approx(dict.fromkeys(SUMMARY_KEYS, 1.0), abs=1e-12)
    assert s["icp"]["n"] == s[f"file:{gt}"]["n"] > 0
    assert s["icp"]["provenance"]["eval_config"]["icp"]["icp_iterations"] == 20
    meta = json.loads((out / "report.json").read_text())
    assert meta["dataset"] == "lmo" and meta["labels"]["icp"] == "icp" and meta["instances"] == s["icp"]["n"]
    for f in ("report.json", "table.md", "table.csv", "instances.csv", "recall_rotation.png", "recall_translation.png",
              "recall_add.png", "recall_bop.png", "results/icp_lmo-test.csv", "results/file-gt_lmo-test.csv"):
        assert (out / f).exists(), f
    with open(out / "results/icp_lmo-test.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    assert len(rows[0]["R"].split()) == 9 and len(rows[0]["t"].split()) == 3
    assert "| icp |" in (out / "table.md").read_text() and "| icp |" in r.stdout
    # the results CSV we wrote scores the same when read back as file:
    r2 = run_cli("evaluate", "--preset", "smoke", "--method", f"file:{out}/results/icp_lmo-test.csv",
                 "--bop-root", str(rendered), "--dataset", "lmo", "--out", str(tmp_path / "rep2"), "--no-progress")
    assert r2.returncode == 0, r2.stderr
    s2 = json.loads((tmp_path / "rep2" / "summary.json").read_text())[f"file:{out}/results/icp_lmo-test.csv"]
    for k in SUMMARY_KEYS:
        assert s2[k] == pytest.approx(s["icp"][k], abs=1e-6), k


def _shifted_csv(root, path, dx_mm):
    """The ground truth with every translation moved by ``dx_mm`` along the camera x axis."""
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    gt = json.loads((root / "lmo/test/000001/scene_gt.json").read_text())
    for im, lst in gt.items():
        for g in lst:
            t = np.array(g["cam_t_m2c"], dtype=float) + [dx_mm, 0.0, 0.0]
            rows.append(f"1,{im},{g['obj_id']},1,{' '.join(map(str, g['cam_R_m2c']))},{' '.join(repr(float(x)) for x in t)},0.1")
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.mark.slow
def test_known_pose_errors_give_the_recalls_worked_out_by_hand(rendered, tmp_path):
    """Estimates = GT rotation, GT translation + 15 mm along camera x. By hand, per
    instance of an object of diameter d (mm) at GT pose (R, t):
    rotation error 0 (R@5/10/20 = 1); translation error 1.5 cm (t@1cm = 0, t@2cm = t@5cm = 1);
    every model point moves by 15 mm, so ADD = MSSD = 15 mm (the objects here have no
    symmetry): ADD@0.1d = [15 < 0.1 d], MSSD recall = mean over f = 0.05 .. 0.5 of
    [15 < f d]; a point at depth z projects fx * 15 / z pixels away, so MSPD = fx * 15 /
    min z over the model's vertices, recall = mean over k = 5 .. 50 of [MSPD < k w / 640].
    A 1 m shift puts the object out of sight: every recall but rotation is 0, VSD too."""
    import trimesh

    near, far = _shifted_csv(rendered, tmp_path / "near.csv", 15.0), _shifted_csv(rendered, tmp_path / "far.csv", 1000.0)
    out = tmp_path / "rep"
    r = run_cli("evaluate", "--preset", "smoke", "--method", f"file:{near}", "--method", f"file:{far}",
                "--bop-root", str(rendered), "--dataset", "lmo", "--split", "test", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    lmo = rendered / "lmo"
    info = json.loads((lmo / "models/models_info.json").read_text())
    gts = json.loads((lmo / "test/000001/scene_gt.json").read_text())
    cams = json.loads((lmo / "test/000001/scene_camera.json").read_text())
    with open(out / "instances.csv") as fh:  # which instances are scored (the BOP targets)
        rows = list(csv.DictReader(fh))
    mine = [x for x in rows if x["method"] == s[f"file:{near}"]["label"]]
    scored = [(int(x["im_id"]), int(x["gt_id"])) for x in mine]
    assert scored
    add, mssd, mspd = [], [], []
    for im, gt_id in scored:
        g = gts[str(im)][gt_id]
        d = float(info[str(g["obj_id"])]["diameter"])
        assert not {"symmetries_discrete", "symmetries_continuous"} & set(info[str(g["obj_id"])])
        add.append(15.0 < 0.1 * d)
        mssd.append(np.mean([15.0 < f * d for f in np.arange(0.05, 0.51, 0.05)]))
        v = trimesh.load(lmo / "models" / f"obj_{g['obj_id']:06d}.ply", process=False).vertices
        z = (v @ np.array(g["cam_R_m2c"]).reshape(3, 3).T + g["cam_t_m2c"])[:, 2]
        fx = cams[str(im)]["cam_K"][0]
        width = Image.open(lmo / "test/000001/depth" / f"{im:06d}.png").size[0]
        px = fx * 15.0 / z.min()
        ks = np.arange(5.0, 51.0, 5.0) * width / 640
        assert np.abs(px / ks - 1).min() > 1e-3, "too close to a threshold to decide by hand"
        mspd.append(np.mean(px < ks))
    m = s[f"file:{near}"]
    assert m["n"] == len(scored)
    want = {"R@5deg": 1.0, "R@10deg": 1.0, "R@20deg": 1.0, "t@1cm": 0.0, "t@2cm": 1.0, "t@5cm": 1.0,
            "ADD@0.1d": np.mean(add), "AR_MSSD": np.mean(mssd), "AR_MSPD": np.mean(mspd)}
    assert {k: m[k] for k in want} == pytest.approx(want, abs=1e-12)
    assert 0.0 < m["AR_VSD"] < 1.0  # 15 mm is the VSD visibility tolerance: partly correct
    assert m["AR"] == pytest.approx((m["AR_VSD"] + m["AR_MSSD"] + m["AR_MSPD"]) / 3, abs=1e-12)
    # per-instance shares (one object per image here): the same recalls instance by instance,
    # and their means are the summary's (csv rounds to 6 digits)
    assert [float(x["mssd_recall"]) for x in mine] == pytest.approx(mssd, abs=1e-6)
    assert [float(x["mspd_recall"]) for x in mine] == pytest.approx(mspd, abs=1e-6)
    for col, key in (("vsd_recall", "AR_VSD"), ("ar", "AR")):
        assert np.mean([float(x[col]) for x in mine]) == pytest.approx(m[key], abs=1e-5)
    far_rows = [x for x in rows if x["method"] == s[f"file:{far}"]["label"]]
    assert {float(x["ar"]) for x in far_rows} == {0.0}
    m = s[f"file:{far}"]
    want = dict.fromkeys(SUMMARY_KEYS, 0.0) | {"R@5deg": 1.0, "R@10deg": 1.0, "R@20deg": 1.0}
    assert m["n"] == len(scored) and {k: m[k] for k in SUMMARY_KEYS} == pytest.approx(want, abs=1e-12)


@pytest.mark.parametrize("case", ["no_root", "bad_csv", "unknown_method", "bad_set", "bad_dataset"])
def test_bad_input_exits_2_and_leaves_nothing(rendered, tmp_path, case, capsys):
    out = tmp_path / "rep"
    args = ["evaluate", "--preset", "smoke", "--bop-root", str(rendered), "--dataset", "lmo", "--out", str(out),
            "--no-progress"]
    if case == "no_root":
        args[args.index("--bop-root") + 1] = str(tmp_path / "nope")
        args += ["--method", "icp"]
    elif case == "bad_csv":
        bad = tmp_path / "bad.csv"
        bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,1,1 0 0,0 0 1,1\n")
        args += ["--method", f"file:{bad}"]
    elif case == "unknown_method":
        args += ["--method", "nosuch"]
    elif case == "bad_set":
        args += ["--method", "icp", "--set", "eval.icp.voxle=3"]
    else:
        args[args.index("--dataset") + 1] = "tless"
        args += ["--method", "icp"]
    # one case through a real subprocess, the others through the entry point in-process
    r = run_cli(*args) if case == "no_root" else run_here(capsys, *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "error" in r.stderr.lower()
    assert not out.exists()


def test_render_bop_refuses_existing_output(rendered):
    r = run_cli("render-bop", "--preset", "smoke", "--out", str(rendered), "--models",
                str(rendered / "lmo" / "models"), "--dataset", "lmo", "--scenes", "1", "--images-per-scene", "1")
    assert r.returncode == 2 and "exists" in r.stderr


def test_render_bop_bad_models_folder(tmp_path):
    r = run_cli("render-bop", "--preset", "smoke", "--out", str(tmp_path / "o"), "--models", str(tmp_path / "none"))
    assert r.returncode == 2 and "models_info.json" in r.stderr
    assert not (tmp_path / "o" / "none").exists() and not (tmp_path / "o" / "dataset").exists()


def test_methods_in_worker_processes_give_the_in_process_results(rendered, tmp_path):
    """eval.workers = 2 registers the methods in two spawned processes: the same poses and
    scores as one process (icp and our seeded Super4PCS are deterministic), listed in the order
    the methods were given, a results CSV next to them; the per-instance seconds may differ."""
    from autosynth.config import load_preset
    from autosynth.eval.evaluate import eval_workers, evaluate

    gt = _gt_csv(rendered, tmp_path / "gt.csv")
    methods = ["icp", f"file:{gt}", "super4pcs"]
    out = {}
    for w in (1, 2):
        cfg = load_preset("smoke", [f"eval.workers={w}"])
        out[w] = evaluate(methods, rendered, "lmo", out=tmp_path / f"w{w}", config=cfg)
    assert list(out[2]) == methods
    drop = {"seconds_per_instance", "provenance"}
    for m in methods:
        assert {k: v for k, v in out[2][m].items() if k not in drop} == {k: v for k, v in out[1][m].items() if k not in drop}

    def rows(w):
        with open(tmp_path / f"w{w}" / "instances.csv") as fh:
            return [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(fh)]
    assert rows(2) == rows(1)
    assert eval_workers({"workers": 0}, 5) >= 1 and eval_workers({"workers": 3}, 2) == 2
    assert eval_workers({"workers": 1}, 9) == 1
