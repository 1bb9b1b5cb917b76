"""The policy draw and estimators of benchmarks/bench_reliability.py (no trials)."""

from __future__ import annotations

import argparse
import sys

import numpy as np
import pytest

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_reliability as br  # noqa: E402


def test_ordinary_policies_are_seeded_distinct_and_not_extreme():
    a = br.ordinary_policies(40, 7)
    assert a == br.ordinary_policies(40, 7) and a != br.ordinary_policies(40, 8)
    assert len(set(a.values())) == 40
    for labels in a.values():
        v = [int(x) for x in labels.split(",")]
        assert len(v) == 11 and v.count(0) < 6 and v.count(8) < 6
    # the first draws do not depend on how many are asked for
    assert list(br.ordinary_policies(5, 7).values()) == list(a.values())[:5]


def test_estimators_of_one_trial_record():
    rec = {"fitness_last_at": {"500": 4.0, "600": 3.0, "700": 2.0, "1000": 1.0},
           "fitness_at": {"500": 40.0, "600": 30.0, "700": 20.0, "1000": 10.0}}
    e = br.estimators(rec, tail=3)
    assert e["last@1000"] == 1.0 and e["ema@600"] == 30.0
    assert e["tail@1000"] == pytest.approx(2.0) and e["tail@700"] == pytest.approx(3.0)
    assert "tail@600" not in e  # fewer than 3 score points end there
    # a relative-score trial: the ratios are the fitness, the D_tgt Chamfer of the same trial beside them
    rel = {**rec, "fitness_score": "relative", "target_at": {"500": 8.0, "600": 6.0, "700": 5.0, "1000": 1.0}}
    e = br.estimators(rel, tail=3)
    assert e["tail@1000"] == pytest.approx(2.0) and e["tgt_last@600"] == 6.0
    assert e["tgt_tail@1000"] == pytest.approx(4.0) and e["tgt_tail@700"] == pytest.approx(19.0 / 3)
    assert "tgt_tail@600" not in e and "tgt_last@500" in e
    assert not any(k.startswith("tgt_") for k in br.estimators({**rel, "fitness_score": "target"}, tail=3))


def test_agreement_reads_the_preset_fitness_of_each_budget_from_cached_trials(tmp_path):
    """--agreement --report on a cache written by hand: the quick fitness is the mean of the
    raw scores at 600..1000 (a 1000-iteration fitness with tail 5 every 100, set as the quick
    preset had it until 2026-12-24), the long one at 3600..4000, both read from the one long
    trial (constant rate); Spearman of the seed means and per seed, worked by hand."""
    import argparse
    import json

    sets = ["fitness.iterations=1000", "fitness.tail=5", "fitness.tail_every=100", "fitness.repeats=1"]

    pols = br.ordinary_policies(4, 5)
    # policy i, seed s: raw score at every tail point = base + offset; the tail mean is then base + mean(offset)
    quick = {0: [1.0, 1.2], 1: [2.0, 2.2], 2: [3.0, 2.9], 3: [4.0, 4.1]}
    long = {0: [2.0, 2.0], 1: [1.0, 1.1], 2: [3.0, 3.1], 3: [4.0, 3.9]}  # policies 0 and 1 swap
    offsets = [0.0, 0.1, 0.2, 0.3, 0.4]  # at t, t-100, ...: mean 0.2 (and 0.8 apart over 400 at 4000)
    # constant rate (the quick preset): one 4000-iteration trial per policy and seed, scored at both tails
    for i, labels in enumerate(pols.values()):
        for s in (0, 1):
            scores = {}
            for b, table in ((1000, quick), (4000, long)):
                scores.update({str(b - j * 100): table[i][s] + offsets[j] for j in range(5)})
            sub = argparse.Namespace(preset="quick", iterations=4000, ema=0.0,
                                     score_at=sorted(int(t) for t in scores if t != "4000"), set=sets)
            rec = {"fitness_last_at": scores, "seconds": 40.0, "load_average": [1.0, 1.0, 1.0]}
            br.cache_file(tmp_path, sub, labels, s).write_text(json.dumps(rec))
    out = tmp_path / "agree.json"
    assert br.main(["--agreement", "4000", "--policies", "4", "--policy-seed", "5", "--seeds", "2", "--report",
                    "--cache", str(tmp_path), "--out", str(out), "--boot", "200",
                    *[a for v in sets for a in ("--set", v)]]) == 0
    d = json.loads(out.read_text())
    assert d["quick"][list(pols)[2]] == pytest.approx([3.2, 3.1])
    assert d["long"][list(pols)[1]] == pytest.approx([1.2, 1.3])
    # seed means: quick 1.3, 2.3, 3.15, 4.25 (ranks 1-4); long 2.2, 1.25, 3.25, 4.15 (ranks 2, 1, 3, 4)
    # Spearman = 1 - 6 * (1 + 1) / (4 * 15) = 0.8; per seed the same swap: 0.8 and 0.8
    assert d["spearman_seed_mean"] == pytest.approx(0.8)
    assert d["spearman_per_seed"] == pytest.approx([0.8, 0.8])
    assert d["kendall_seed_mean"] == pytest.approx(4 / 6)
    lo, hi = d["spearman_seed_mean_ci95"]
    assert lo <= 0.8 <= hi
    assert d["quick_iterations"] == 1000 and d["long_iterations"] == 4000 and "machine_limit" in d
    assert d["quick_is_prefix_of_long"] is True
    assert out.with_suffix(".png").stat().st_size > 0  # the scatter of quick against long


def test_repeats_splits_one_training_is_the_plain_seed_to_seed_spearman():
    """r = 1 with two seeds: the one split is the two columns, Spearman exactly theirs;
    policies far apart against their noise give ICC and Spearman near 1 for r = 2."""
    import reliability as rel  # benchmarks/reliability.py

    x = np.array([[1.0, 1.4], [2.0, 1.1], [3.0, 3.5], [4.0, 2.9], [5.0, 5.2]])
    res = br.repeats_splits(x, 1, draws=5, boot=20)
    assert res["spearman"] == rel.spearman(x[:, 0], x[:, 1])
    rng = np.random.default_rng(0)
    y = np.arange(8.0)[:, None] * 10 + rng.standard_normal((8, 6))
    res = br.repeats_splits(y, 2, draws=20, boot=20)
    assert res["icc1"] > 0.99 and res["spearman"] == 1.0 and res["repeats"] == 2


def test_run_one_trains_the_iterations_it_is_given_over_a_set_budget(monkeypatch):
    """--agreement passes the long budget as ``iterations`` while ``--set
    fitness.iterations=Q`` names the quick one: the trial must train the long budget."""
    import autosynth.fitness as fitness

    seen = {}

    def fake_trial(labels, target, cfg, seed, score_at=()):
        seen["iterations"] = cfg["fitness"]["iterations"]
        raise RuntimeError("stop here")

    monkeypatch.setattr(fitness, "run_trial", fake_trial)
    args = argparse.Namespace(preset="smoke", iterations=40, ema=0.0, score_at=[10], set=["fitness.iterations=10"])
    with pytest.raises(RuntimeError):
        br.run_one("1,1,1,1,1,1,1,1,1,1,1", 0, args)
    assert seen["iterations"] == 40
