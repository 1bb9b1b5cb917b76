"""experiments/fpfh_coverage.py: the coverage distances worked by hand, and the whole script on
the smoke preset's pair settings with three hand-made training sets."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from tests.support.common import DATA  # noqa: E402
from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "experiments"))
import _common  # noqa: E402
import fpfh_coverage as cov  # noqa: E402


def test_coverage_is_the_mean_nearest_distance_each_way():
    syn = np.array([[0.0, 0.0], [2.0, 0.0], [10.0, 0.0]])
    ref = np.array([[1.0, 0.0], [2.0, 3.0]])
    cover, reach = cov.coverage(syn, ref)
    assert cover == pytest.approx((1.0 + 3.0) / 2)  # (1,0) -> 1 from (0,0) or (2,0); (2,3) -> 3 from (2,0)
    assert reach == pytest.approx((1.0 + 1.0 + np.hypot(8.0, 3.0)) / 3)


@pytest.mark.slow
def test_the_script_scores_every_set_against_each_reference(tmp_path, monkeypatch):
    monkeypatch.setattr(_common, "RESULTS_MD", tmp_path / "results.md")
    monkeypatch.setattr(_common, "RESULTS_DIR", tmp_path / "json")
    pols = {"a": "0,8,6,0,3,1,0,4,3,8,2", "b": "5,3,1,1,7,1,1,8,2,5,8", "c": "8,8,8,8,8,8,8,8,8,8,8"}
    acc = {"a": 0.8, "b": 0.6, "c": 0.3}
    doc = {"preset": "cpu", "policies": pols,
           "datasets": {"lmo": {"metrics": {m: {"accuracy": acc} for m in ("R@10deg", "AR")}}}}
    accf = tmp_path / "acc.json"
    accf.write_text(json.dumps(doc))
    models = DATA / "bop_lmo" / "models"
    cov.main(["--accuracy", str(accf), "--models", f"lmo={models}", "--shapes", "4", "--views", "4", "--draws", "50"])
    res = json.loads((tmp_path / "json" / "fpfh_coverage.json").read_text())
    assert set(res["values"]) == set(pols)
    assert set(res["values"]["a"]) == {"spread", "cover_bunny", "reach_bunny", "cover_lmo", "reach_lmo"}
    assert all(v > 0 and np.isfinite(v) for rec in res["values"].values() for v in rec.values())
    assert set(res["datasets"]["lmo"]["AR"]) == set(res["values"]["a"])
