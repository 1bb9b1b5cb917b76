"""A pipeline run's report.md says which of its inputs it could not read (no silent skips)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from autosynth.pipeline_summary import write_report


def _run(tmp_path):
    out = tmp_path / "run"
    (out / "stages").mkdir(parents=True)
    (out / "best_policy.json").write_text(json.dumps({"policy": {"rotation": 4}, "fitness": 1.5}))
    (out / "stages" / "search.json").write_text(json.dumps({"seconds": 2.0}))
    (out / "models" / "bpnet-searched").mkdir(parents=True)
    (out / "models" / "idam-searched").mkdir(parents=True)
    (out / "models" / "idam-searched" / "metrics.json").write_text(json.dumps({"seconds": 12.5}))
    return out


def _write(out):
    return write_report({"preset": "smoke", "seed": 0}, SimpleNamespace(target="bunny.ply"), out, ["searched"], {}, [])


def test_corrupt_training_log_is_named_in_a_warning(tmp_path):
    out = _run(tmp_path)
    bad = out / "models" / "bpnet-searched" / "metrics.json"
    bad.write_text('{"seconds": 3.0, ')  # torn by a kill mid-write
    with pytest.warns(UserWarning, match="skipped a training log") as rec:
        report = _write(out).read_text()
    assert str(bad) in str(rec[0].message) and "malformed training log" in str(rec[0].message)
    assert "| train-idam-searched | 12.5 |" in report  # the readable log is still used
    assert "train-bpnet-searched" not in report


def test_malformed_journal_lines_are_counted_in_a_warning(tmp_path):
    out = _run(tmp_path)
    (out / "search").mkdir()
    j = out / "search" / "journal.jsonl"
    j.write_text(json.dumps({"trial": 0, "fitness": 2.0, "seconds": 1.0}) + "\n{\"trial\": 1, \"fitn\n")
    with pytest.warns(UserWarning, match=r"skipped 1 malformed line\(s\) of .*journal.jsonl \(line 2\)"):
        report = _write(out).read_text()
    assert "Search: 1 trials (0 failed)" in report


def test_readable_inputs_give_no_warning(tmp_path, recwarn):
    report = _write(_run(tmp_path)).read_text()
    assert "| train-idam-searched | 12.5 |" in report and not [w for w in recwarn if "skipped" in str(w.message)]


def test_cost_has_one_row_per_training_and_says_when_it_was_resumed(tmp_path):
    out = _run(tmp_path)
    (out / "models" / "bpnet-searched" / "metrics.json").write_text(
        json.dumps({"seconds": 408.6, "steps": 1000, "steps_this_run": 600}))
    (out / "stages" / "train-bpnet-searched.json").write_text(json.dumps({"seconds": 413.9}))
    report = _write(out).read_text()
    rows = [r for r in report.splitlines() if r.startswith("| train")]
    assert rows == ["| train-bpnet-searched | 413.9 | resumed: this part ran 600 of 1000 steps (408.6 s in the loop) |",
                    "| train-idam-searched | 12.5 | training loop only |"]
