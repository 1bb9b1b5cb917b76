"""`autosynth render-bop` and `autosynth evaluate` through the real console entry point."""

import csv
import json

import pytest
from conftest import DATA, run_cli

from autosynth.eval.score import SUMMARY_KEYS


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
        assert all(0.0 <= m[k] <= 1.0 for k in SUMMARY_KEYS)
    assert s[f"file:{gt}"]["AR"] == pytest.approx(1.0)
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


@pytest.mark.parametrize("case", ["no_root", "bad_csv", "unknown_method", "bad_set", "bad_dataset"])
def test_bad_input_exits_2_and_leaves_nothing(rendered, tmp_path, case):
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
    r = run_cli(*args)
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
