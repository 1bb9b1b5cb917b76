"""Journal: durable appends, cut-off last line tolerated, corrupt lines named."""

from __future__ import annotations

import json

import pytest

from autosynth.errors import InputError
from autosynth.search.journal import Journal, deterministic_view, read_journal


def rec(t, fitness=1.5, **kw):
    r = {"trial": t, "kind": "init", "parent": None, "policy": {"rotation": 1}, "labels": [1] * 11,
         "fitness": fitness, "status": "ok" if fitness is not None else "failed", "seed": 7 + t,
         "seconds": 0.1 * t, "worker": f"h:{t}", "started": "x", "finished": "y", "attempts": [],
         "result": {}, "error": None}
    r.update(kw)
    return r


def test_append_and_read_roundtrip(tmp_path):
    p = tmp_path / "journal.jsonl"
    with Journal(p) as j:
        for t in range(5):
            j.append(rec(t, fitness=None if t == 3 else float(t)))
    jr = read_journal(p)
    assert [r["trial"] for r in jr.records] == list(range(5))
    assert jr.records[3]["fitness"] is None and jr.records[3]["status"] == "failed"
    assert jr.dropped_tail is None and jr.good_bytes == p.stat().st_size
    # each line is one JSON object
    assert len(p.read_text().splitlines()) == 5
    assert read_journal(tmp_path / "missing.jsonl").records == []


def test_nan_fitness_written_as_null(tmp_path):
    p = tmp_path / "journal.jsonl"
    with Journal(p) as j:
        j.append(rec(0, fitness=None, result={"curve": [float("nan"), 1.0]}))
    line = json.loads(p.read_text())
    assert line["result"]["curve"] == [None, 1.0]


@pytest.mark.parametrize("cut", [1, 10, 40])
def test_cut_off_last_line_is_tolerated_and_repaired(tmp_path, cut):
    p = tmp_path / "journal.jsonl"
    with Journal(p) as j:
        for t in range(3):
            j.append(rec(t))
    good = p.stat().st_size
    line = (json.dumps(rec(3)) + "\n").encode()
    with open(p, "ab") as fh:
        fh.write(line[:cut])  # killed while writing
    jr = read_journal(p)
    assert [r["trial"] for r in jr.records] == [0, 1, 2]
    assert jr.good_bytes == good and jr.warnings and "line 4" in jr.warnings[0]
    # reopening cuts the partial line away before appending
    with Journal(p).open(good_bytes=jr.good_bytes) as j:
        j.append(rec(3))
    assert [r["trial"] for r in read_journal(p).records] == [0, 1, 2, 3]


def test_corrupt_middle_line_is_an_error_naming_the_line(tmp_path):
    p = tmp_path / "journal.jsonl"
    lines = [json.dumps(rec(t)) for t in range(4)]
    lines[1] = lines[1][:25] + "#garbage"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"journal.jsonl.*line 2.*corrupt"):
        read_journal(p)


@pytest.mark.parametrize("bad, msg", [
    ({"status": "weird"}, "status"),
    ({"trial": -1}, "trial"),
    ({"fitness": "x"}, "fitness"),
    ({"fitness": 1.0, "status": "failed"}, "does not match"),
    ({"kind": "mystery"}, "kind"),
    ({"labels": "1,2"}, "labels"),
    ({"policy": [1]}, "policy"),
])
def test_invalid_record_fields(tmp_path, bad, msg):
    p = tmp_path / "journal.jsonl"
    p.write_text(json.dumps(rec(0)) + "\n" + json.dumps(rec(1, **bad)) + "\n" + json.dumps(rec(2)) + "\n")
    with pytest.raises(InputError, match=f"line 2.*{msg}"):
        read_journal(p)


def test_missing_key_and_duplicate_trial(tmp_path):
    p = tmp_path / "journal.jsonl"
    r = rec(1)
    del r["parent"]
    p.write_text(json.dumps(rec(0)) + "\n" + json.dumps(r) + "\n")
    with pytest.raises(InputError, match="line 2: missing key 'parent'"):
        read_journal(p)
    p.write_text(json.dumps(rec(0)) + "\n" + json.dumps(rec(0)) + "\n")
    with pytest.raises(InputError, match="line 2: trial 0 already recorded on line 1"):
        read_journal(p)


def test_a_complete_but_invalid_last_record_is_an_error(tmp_path):
    # a full, newline-terminated line with wrong content is not a cut-off write
    p = tmp_path / "journal.jsonl"
    p.write_text(json.dumps(rec(0)) + "\n" + json.dumps(rec(1, status="bogus")) + "\n")
    with pytest.raises(InputError, match="line 2"):
        read_journal(p)


def test_deterministic_view_drops_timing_fields():
    a = [rec(1), rec(0)]
    b = [rec(0, seconds=9, worker="other"), rec(1, started="later")]
    assert deterministic_view(a) == deterministic_view(b)
    assert deterministic_view(a, sort=False) != deterministic_view(b, sort=False)
    assert "seconds" not in deterministic_view(a)[0]
