"""benchmarks/bench_multifidelity.py end to end on smoke settings: cost bookkeeping,
shared evaluations and the paired comparison, checked against the searches' journals."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_multifidelity as bm  # noqa: E402

from autosynth.search.journal import read_journal  # noqa: E402

pytestmark = pytest.mark.slow


def test_smoke_comparison_matches_the_journals(tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "mf.json"
    assert bm.main(["--smoke", "--seeds", "0,1", "--cache", str(cache), "--out", str(out), "--workers", "1"]) == 0
    res = json.loads(out.read_text())
    rungs = res["rungs"]
    assert rungs == [10, 40]
    evals = {}
    for f in (cache / "eval").glob("*.json"):
        e = json.loads(f.read_text())
        evals[e["labels"], e["seed"]] = e["fitness"]
    for row in res["rows"]:
        plain, mf = row["plain"], row["multifidelity"]
        jp = read_journal(cache / f"plain-seed{row['seed']}" / "journal.jsonl").records
        jm = read_journal(cache / f"multifidelity-seed{row['seed']}" / "journal.jsonl").records
        # plain: every trial trains fitness.iterations (20 in the smoke settings), none is promoted
        assert plain["promotions"] == 0 and plain["iterations_trained"] == 20 * len(jp) == 20 * plain["individuals"]
        # multi-fidelity: a rung-0 trial trains 10, a promotion continues 10 -> 40 (30 more)
        promo = [r for r in jm if r["kind"] == "promote"]
        assert mf["promotions"] == len(promo) >= 1
        assert mf["iterations_trained"] == 10 * (len(jm) - len(promo)) + 30 * len(promo)
        assert mf["best_iterations"] == 40 and mf["best_rung"] == 1
        # the best's long score is the mean over the evaluation seeds, shared between arms
        for arm in (plain, mf):
            assert arm["long_fitness"] == pytest.approx(np.mean([evals[arm["best_labels"], s] for s in res["eval_seeds"]]))
        assert row["difference"] == pytest.approx(mf["long_fitness"] - plain["long_fitness"])
    d = [r["difference"] for r in res["rows"]]
    s = res["summary"]
    assert s["difference_mean"] == pytest.approx(np.mean(d))
    assert min(d) - 1e-12 <= s["difference_ci95"][0] <= s["difference_mean"] <= s["difference_ci95"][1] <= max(d) + 1e-12
    assert s["every_seed_at_least_as_good"] == all(x <= 0 for x in d)
    # a rerun reuses every search and evaluation
    mtimes = {p: p.stat().st_mtime_ns for p in cache.rglob("*.json")}
    assert bm.main(["--smoke", "--seeds", "0,1", "--cache", str(cache), "--out", str(out), "--workers", "1"]) == 0
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.json")} == mtimes
    assert json.loads(out.read_text())["rows"] == res["rows"]
