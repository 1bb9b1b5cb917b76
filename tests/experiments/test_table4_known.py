"""experiments/table4_known.py on hand-made inputs: an accuracy file as table4_fitness.py
writes it, cached fitness trials, the correlations and derived definitions worked by hand."""

from __future__ import annotations

import json
import sys

import pytest

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "experiments"))
import _common  # noqa: E402
import table4_known as t4k  # noqa: E402

POLICIES = {"a": "0,8,6,0,3,1,0,4,3,8,2", "b": "5,3,1,1,7,1,1,8,2,5,8", "c": "3,1,0,0,7,7,7,2,1,7,2"}


def test_table4_known_reads_accuracy_and_derives_the_control_and_the_budgets(tmp_path, monkeypatch):
    monkeypatch.setattr(_common, "RESULTS_MD", tmp_path / "results.md")
    monkeypatch.setattr(_common, "RESULTS_DIR", tmp_path / "json")
    acc = {"a": 0.8, "b": 0.6, "c": 0.3}  # a best
    doc = {"preset": "cpu", "policies": POLICIES, "fitness": {"target": {"a": 30.0, "b": 20.0, "c": 10.0}},
           "datasets": {"lmo": {"metrics": {m: {"accuracy": acc} for m in ("R@10deg", "AR")}}}}
    accf = tmp_path / "acc.json"
    accf.write_text(json.dumps(doc))
    out = tmp_path / "out"
    (out / "fitness").mkdir(parents=True)
    # relative: a 1.2 < b 1.5 < c 1.8 (follows accuracy); its held-out Chamfer: the other way round;
    # registration: a < c < b at 300 steps, a < b < c after 100
    rel = {"a": (1.1, 1.3, 30.0), "b": (1.5, 1.5, 20.0), "c": (1.7, 1.9, 10.0)}
    reg = {"a": (0.30, 0.32, 0.40), "b": (0.50, 0.52, 0.45), "c": (0.40, 0.42, 0.50)}
    for name, labels in POLICIES.items():
        key = labels.replace(",", "")
        for s in (0, 1):
            (out / "fitness" / f"cpu-relative-{key}-s{s}.json").write_text(json.dumps(
                {"fitness": rel[name][s], "fitness_holdout": rel[name][2], "seconds": 2.0}))
            (out / "fitness" / f"cpu-registration-{key}-s{s}.json").write_text(json.dumps(
                {"fitness": reg[name][s], "fitness_at": {"100": reg[name][2], "200": reg[name][2],
                                                         "300": reg[name][s]}, "seconds": 4.0}))
    t4k.main(["--accuracy", str(accf), "--out", str(out), "--variant", "relative", "--variant", "registration",
              "--draws", "200", "--key", "t4k"])
    res = json.loads((tmp_path / "json" / "t4k.json").read_text())
    f = res["fitness"]
    assert f["relative"] == pytest.approx({"a": 1.2, "b": 1.5, "c": 1.8})
    assert f["holdout"] == {"a": 30.0, "b": 20.0, "c": 10.0}
    assert f["registration"] == pytest.approx({"a": 0.31, "b": 0.51, "c": 0.41})
    assert f["registration@100"] == {"a": 0.40, "b": 0.45, "c": 0.50}
    assert f["target"] == doc["fitness"]["target"]  # not rerun: read from the accuracy file
    ar = res["datasets"]["lmo"]["AR"]
    assert ar["relative"]["rho"] == pytest.approx(-1.0) and ar["holdout"]["rho"] == pytest.approx(1.0)
    assert ar["registration"]["rho"] == pytest.approx(-0.5) and ar["registration@100"]["rho"] == pytest.approx(-1.0)
    assert ar["relative"]["p_permutation"] == pytest.approx(1 / 6)  # one of the 3! orders is as extreme
    assert res["seed_agreement"]["relative"] == pytest.approx(1.0)
    assert res["seconds_per_trial"] == {"relative": 2.0, "registration": 4.0}
    assert "<!-- t4k -->" in (tmp_path / "results_log.md").read_text()  # a new key: the log page


def test_set_bootstrap_drops_draws_without_a_rank_order():
    rho, ci, kept = t4k.set_bootstrap([1.0, 2.0, 3.0], [3.0, 2.0, 1.0], n=300, seed=0)
    assert rho == pytest.approx(-1.0) and ci == [pytest.approx(-1.0), pytest.approx(-1.0)] and 0 < kept < 300


def test_accuracy_files_pool_their_sets_and_refuse_clashes():
    a = {"preset": "cpu", "policies": {"a": "1,1,1,1,1,1,1,1,1,1,1"}, "fitness": {"target": {"a": 1.0}, "x": {"a": 2.0}},
         "datasets": {"lmo": {"metrics": {"AR": {"accuracy": {"a": 0.5}}}}}}
    b = {"preset": "cpu", "policies": {"b": "2,2,2,2,2,2,2,2,2,2,2"}, "fitness": {"target": {"b": 3.0}},
         "datasets": {"lmo": {"metrics": {"AR": {"accuracy": {"b": 0.7}}}}}}
    p = t4k.pool([a, b])
    assert p["policies"] == {**a["policies"], **b["policies"]}
    assert p["fitness"] == {"target": {"a": 1.0, "b": 3.0}}  # "x" is not measured on b's set
    assert p["datasets"]["lmo"]["metrics"]["AR"]["accuracy"] == {"a": 0.5, "b": 0.7}
    with pytest.raises(SystemExit, match="share set names"):
        t4k.pool([a, a])
    with pytest.raises(SystemExit, match="two presets"):
        t4k.pool([a, {**b, "preset": "quick"}])
