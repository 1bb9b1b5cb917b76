"""experiments/search_curve.py on a hand-written journal: the best-so-far curve and the windows worked by hand."""

from __future__ import annotations

import json
import sys

import pytest

from tests.support.paths import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "experiments"))
import _common  # noqa: E402
import search_curve as sc  # noqa: E402


def _trial(i, fitness, seconds, status="ok"):
    return {"trial": i, "kind": "init" if i < 2 else "child", "labels": [i % 9] * 11, "fitness": fitness,
            "status": status, "seconds": seconds, "started": f"2026-12-25T10:00:{2 * i:02d}+00:00",
            "finished": f"2026-12-25T10:00:{2 * i + 1:02d}+00:00"}


def test_the_curve_of_a_hand_written_journal(tmp_path, monkeypatch):
    monkeypatch.setattr(_common, "RESULTS_MD", tmp_path / "results.md")
    monkeypatch.setattr(_common, "RESULTS_DIR", tmp_path / "json")
    run = tmp_path / "run"
    run.mkdir()
    trials = [_trial(0, 5.0, 10.0), _trial(1, 3.0, 20.0), _trial(2, None, 1.0, status="failed"),
              _trial(3, 4.0, 30.0), _trial(4, 2.0, 40.0)]
    (run / "journal.jsonl").write_text("\n".join(json.dumps(t) for t in trials) + "\n")
    sc.main([str(run), "--window", "2"])
    res = json.loads((tmp_path / "json" / "search_curve.json").read_text())
    assert [r["best"] for r in res["trials"]] == [5.0, 3.0, 3.0, 2.0]  # the failed trial is left out
    assert [(w["trials"], w["mean"], w["best_so_far"]) for w in res["windows"]] == [("1-2", 4.0, 3.0), ("3-4", 3.0, 2.0)]
    assert res["best"] == {"n": 4, "labels": ",".join(["4"] * 11), "fitness": 2.0}
    assert res["seconds_per_trial"] == {"median": 25.0, "min": 10.0, "max": 40.0}
    assert res["wall_seconds"] == 9.0  # 10:00:00 to 10:00:09


def test_a_folder_without_a_journal_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="journal"):
        sc.main([str(tmp_path)])
