"""The policy draw and estimators of benchmarks/bench_reliability.py (no trials)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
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
