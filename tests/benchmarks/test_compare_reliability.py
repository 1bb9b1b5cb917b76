"""benchmarks/compare_reliability.py on hand-made reports, values worked by hand."""

from __future__ import annotations

import json
import sys

import pytest

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
import compare_reliability as cr  # noqa: E402


def _report(values):
    return {"fitness": {"tail@500": values}}


def test_differences_spread_and_rank_agreement_worked_by_hand(tmp_path):
    old = _report({"a": [1.0, 1.2], "b": [2.0, 2.2], "c": [3.0, 3.4]})
    new = _report({"a": [1.1, 1.2], "b": [2.0, 2.0], "c": [3.0, 3.8]})
    r = cr.compare(old, new, "tail@500")
    # per-trial differences: a +0.1, 0; b 0, -0.2; c 0, +0.4
    assert r["diff"]["a"] == pytest.approx([0.1, 0.0]) and r["diff"]["c"] == pytest.approx([0.0, 0.4])
    assert r["abs_diff_median"] == pytest.approx(0.05)  # median of 0.1, 0, 0, 0.2, 0, 0.4
    assert r["abs_diff_max"] == pytest.approx(0.4)
    assert r["rel_diff_max"] == pytest.approx(0.4 / 3.4)
    # pooled within-policy sd of old: deviations +-0.1, +-0.1, +-0.2 over 3 dof -> sqrt(0.12 / 3)
    assert r["within_policy_sd_old"] == pytest.approx((0.12 / 3) ** 0.5)
    assert r["spearman_policy_means_old_new"] == pytest.approx(1.0)  # means 1.1, 2.1, 3.2 vs 1.15, 2.0, 3.4
    assert r["seed_to_seed_spearman_old"] == pytest.approx(1.0)
    # policy c's mean moved by 0.2; its standard error is sd / sqrt(2)
    assert r["largest_policy_mean_shift_in_seed_se"] == pytest.approx(0.2 / ((0.12 / 3) ** 0.5 / 2 ** 0.5))
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(old))
    b.write_text(json.dumps(new))
    out = tmp_path / "out.json"
    assert cr.main([str(a), str(b), "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["abs_diff_max"] == pytest.approx(0.4) and "machine_limit" in written


def test_reports_of_other_trials_or_estimators_are_refused():
    old = _report({"a": [1.0, 1.2], "b": [2.0, 2.2]})
    with pytest.raises(SystemExit, match="same policies"):
        cr.compare(old, _report({"a": [1.0, 1.2], "x": [2.0, 2.2]}), "tail@500")
    with pytest.raises(SystemExit, match="not in the report"):
        cr.compare(old, old, "last@300")
