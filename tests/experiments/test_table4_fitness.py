"""experiments/table4_fitness.py on a hand-made layout: cached fitness trials, evaluation
reports written by hand, the correlation worked by hand (no training, no evaluation run)."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "experiments"))
import _common  # noqa: E402
import table4_fitness as t4  # noqa: E402

from autosynth.eval.estimates import method_label  # noqa: E402

POLICIES = {"a": "0,8,6,0,3,1,0,4,3,8,2", "b": "5,3,1,1,7,1,1,8,2,5,8", "c": "3,1,0,0,7,7,7,2,1,7,2"}


def _report(folder: Path, label: str, ars: list[float], rots: list[float]) -> None:
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text("{}")
    with open(folder / "instances.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["method", "scene_id", "im_id", "gt_id", "ar", "rot_err_deg"])
        w.writeheader()
        for i, (ar, rot) in enumerate(zip(ars, rots)):
            w.writerow({"method": label, "scene_id": 1, "im_id": i, "gt_id": 0, "ar": ar, "rot_err_deg": rot})
        w.writerow({"method": "ransac", "scene_id": 1, "im_id": 0, "gt_id": 0, "ar": 0.0, "rot_err_deg": 90.0})


def test_table4_fitness_correlates_cached_fitness_with_hand_made_reports(tmp_path, monkeypatch):
    monkeypatch.setattr(_common, "RESULTS_MD", tmp_path / "results.md")
    monkeypatch.setattr(_common, "RESULTS_DIR", tmp_path / "json")
    out = tmp_path / "out"
    # fitness (mean of 2 seeds): target a 20, b 19, c 18 (c best); relative a 1.2, b 1.5, c 1.8 (a best)
    fit = {"target": {"a": (19.0, 21.0), "b": (19.0, 19.0), "c": (17.0, 19.0)},
           "relative": {"a": (1.1, 1.3), "b": (1.5, 1.5), "c": (1.7, 1.9)}}
    (out / "fitness").mkdir(parents=True)
    for v, per in fit.items():
        for name, vals in per.items():
            for s, val in enumerate(vals):
                f = out / "fitness" / f"cpu-{v}-{POLICIES[name].replace(',', '')}-s{s}.json"
                f.write_text(json.dumps({"fitness": val, "seconds": 1.0}))
    # accuracy: a best, c worst on both metrics (two instances per report; two seeds for a)
    acc = {"a": [([0.9, 0.7], [5.0, 5.0]), ([0.8, 0.8], [5.0, 20.0])], "b": [([0.6, 0.6], [5.0, 20.0])],
           "c": [([0.2, 0.4], [20.0, 20.0])]}
    args = ["--bop-root", str(tmp_path), "--datasets", "lmo", "--out", str(out), "--fitness-seeds", "2",
            "--draws", "200", "--key", "t4test"]
    for name, reps in acc.items():
        args += ["--row", f"{name}={POLICIES[name]}"]
        for s, (ars, rots) in enumerate(reps):
            run = tmp_path / "runs" / f"{name}_s{s}"
            run.mkdir(parents=True)
            (run / "metrics.json").write_text("{}")
            args += ["--run", f"{name}={run}"]
            _report(out / f"eval_lmo_{method_label(f'bpnet:{run}')}", method_label(f"bpnet:{run}"), ars, rots)
    t4.main(args)
    res = json.loads((tmp_path / "json" / "t4test.json").read_text())
    assert res["fitness"]["target"] == {"a": 20.0, "b": 19.0, "c": 18.0}
    assert res["fitness"]["relative"] == pytest.approx({"a": 1.2, "b": 1.5, "c": 1.8})
    m = res["datasets"]["lmo"]["metrics"]
    assert m["AR"]["accuracy"] == pytest.approx({"a": 0.8, "b": 0.6, "c": 0.3})
    assert m["R@10deg"]["accuracy"] == pytest.approx({"a": 0.75, "b": 0.5, "c": 0.0})
    # relative orders the sets as their accuracy does (rho -1), target the other way (+1)
    assert m["AR"]["spearman"]["relative"]["rho"] == pytest.approx(-1.0)
    assert m["AR"]["spearman"]["target"]["rho"] == pytest.approx(1.0)
    assert m["AR"]["seeds"] == {"a": 2, "b": 1, "c": 1}
    text = (tmp_path / "results_log.md").read_text()  # a new key: the log page
    assert "<!-- t4test -->" in text and "| a | 0,8,6,0,3,1,0,4,3,8,2 | 20.000 | 1.200 | 0.750 (2) | 0.800 (2) |" in text
    # a row without a run, or a run that is not a finished training, is refused
    with pytest.raises(SystemExit, match="run"):
        t4.main(args[:args.index("--run")] + ["--run", f"a={tmp_path / 'nowhere'}"])
