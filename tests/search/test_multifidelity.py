"""The multi-fidelity schedule of the evolution (search.rungs, search.eta):
promotion order, same-fidelity tournaments, replay, and the runner's checkpoints."""

from __future__ import annotations

import json
import math

import pytest

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.search.driver import run_search
from autosynth.search.evolution import Evolution, check_rungs
from autosynth.search.journal import deterministic_view, read_journal
from autosynth.search.strategies import check_search_config
from tests.support.common import BUNNY_SMALL
from tests.support.toy import DEFAULT_OPTIMUM, _bias, closed_form

RUNGS = (1, 4, 16)
TOY = "tests.support.toy:fitness"


def toy(labels, iterations, fid=6.0):
    """The toy fitness at a training budget: a per-policy bias that fades with iterations."""
    return closed_form(labels, DEFAULT_OPTIMUM) + fid * _bias(labels) / math.sqrt(iterations)


def drive(ev, stop_after=None, check=None):
    """Serial ask/tell loop on the toy fitness; returns journal-like records."""
    recs = []
    while not ev.finished():
        job = ev.ask()
        assert job is not None, "serial loop must never stall"
        if check:
            check(ev, job, recs)
        fit = toy(job.labels, job.iterations)
        ev.tell(job.trial, fit)
        d = job.to_dict()
        d["fitness"] = fit
        recs.append(d)
        if stop_after is not None and len(recs) >= stop_after:
            break
    return recs


def _at_rung(recs, r):
    """member -> fitness told at rung r so far."""
    out = {}
    for x in recs:
        if x["rung"] == r:
            out[x["member"] if x["kind"] == "promote" else x["trial"]] = x["fitness"]
    return out


def _promotable(recs, r, eta):
    told = _at_rung(recs, r)
    up = set(_at_rung(recs, r + 1)) | {x["member"] for x in recs if x["kind"] == "promote" and x["rung"] == r + 1}
    top = sorted(told, key=lambda m: (told[m], m))[:len(told) // eta]
    return [m for m in top if m not in up]


def test_promotion_order_is_asha_highest_rung_first():
    """Every job is the one ASHA asks for, checked against an independent recomputation
    from the records told so far (serial: all earlier jobs are told)."""
    eta = 2
    seen = {"promote": 0, "new": 0}

    def check(ev, job, recs):
        expect = None
        for r in range(len(RUNGS) - 2, -1, -1):
            cand = _promotable(recs, r, eta)
            if cand:
                expect = (cand[0], r + 1)
                break
        if job.kind == "promote":
            seen["promote"] += 1
            assert (job.member, job.rung) == expect
            assert job.iterations == RUNGS[job.rung]
            assert list(job.labels) == next(x["labels"] for x in recs if x["trial"] == job.member)
        else:
            seen["new"] += 1
            assert expect is None, f"new individual {job.trial} asked while {expect} was promotable"
            assert job.rung == 0 and job.iterations == RUNGS[0]

    recs = drive(Evolution(None, 4, 24, seed=3, rungs=RUNGS, eta=eta), check=check)
    assert seen["new"] == 24 and seen["promote"] > 0
    # at the end nothing is left to promote; asynchronous promotion (a member promoted while
    # it was in the top 1/eta of the few told then) may promote more than floor(n / eta)
    n0 = len(_at_rung(recs, 0))
    n1 = len(_at_rung(recs, 1))
    n2 = len(_at_rung(recs, 2))
    assert n0 == 24 and n0 > n1 >= n0 // eta and n1 > n2 >= n1 // eta
    for r in (0, 1):
        assert _promotable(recs, r, eta) == []


def test_tournaments_compare_at_the_same_fidelity():
    ev = Evolution(None, 4, 30, seed=5, rungs=RUNGS, eta=2)
    recs = drive(ev)
    children = [x for x in recs if x["kind"] == "child"]
    assert children
    mixed = 0
    for c in children:
        before = recs[:recs.index(c)]
        a, b = c["tournament"]
        rung_of = {m: max(r for r in range(len(RUNGS)) if m in _at_rung(before, r)) for m in (a, b)}
        r = min(rung_of.values())
        mixed += rung_of[a] != rung_of[b]
        fa, fb = _at_rung(before, r)[a], _at_rung(before, r)[b]
        winner = a if (fa, a) <= (fb, b) else b
        assert c["parent"] == winner
    assert mixed > 0, "the run must hold tournaments between members at different rungs"


def test_best_is_the_best_at_the_highest_rung():
    ev = Evolution(None, 4, 20, seed=1, rungs=RUNGS, eta=2)
    recs = drive(ev)
    top = _at_rung(recs, 2)
    b = ev.best()
    assert top and b.trial == min(top, key=lambda m: (top[m], m)) and b.rungs[2] == top[b.trial]


@pytest.mark.parametrize("cut", [1, 4, 7, 12, 19, 25])
def test_serial_replay_mid_rung_continues_exactly(cut):
    full = drive(Evolution(None, 4, 20, seed=8, rungs=RUNGS, eta=2))
    assert cut < len(full)
    ev = Evolution(None, 4, 20, seed=8, rungs=RUNGS, eta=2)
    ev.replay(full[:cut])
    assert full[:cut] + drive(ev) == full


def test_without_rungs_nothing_changes():
    a = Evolution(None, 4, 12, seed=2)
    b = Evolution(None, 4, 12, seed=2, rungs=[500], eta=3)  # one rung: no schedule
    ra = drive_plain(a)
    assert ra == drive_plain(b)
    assert all("rung" not in x for x in ra)


def drive_plain(ev):
    recs = []
    while not ev.finished():
        job = ev.ask()
        ev.tell(job.trial, closed_form(job.labels, DEFAULT_OPTIMUM))
        recs.append(job.to_dict())
    return recs


def test_rung_validation():
    assert check_rungs(None) == () and check_rungs([]) == () and check_rungs([7]) == ()
    assert check_rungs([1, 5], 2) == (1, 5)
    for bad in ([5, 5], [5, 1], [0, 3], "500,2000", [1, "x"]):
        with pytest.raises(ValueError):
            check_rungs(bad)
    with pytest.raises(ValueError, match="eta"):
        check_rungs([1, 2], eta=1)
    with pytest.raises(ValueError, match="reevaluate"):
        Evolution(None, 4, 8, rungs=[1, 2], reevaluate=True)
    base = {"strategy": "evolution", "trials": 8, "population": 4}
    with pytest.raises(InputError, match="search.rungs"):
        check_search_config({**base, "rungs": [3, 2]})
    with pytest.raises(InputError, match="needs search.strategy evolution"):
        check_search_config({**base, "strategy": "random", "rungs": [1, 2]})
    with pytest.raises(InputError, match="reevaluate"):
        check_search_config({**base, "rungs": [1, 2], "reevaluate": True})


# ----------------------------------------------------------------------------- runner
def _cfg(*sets):
    return load_preset("smoke", ["threads=1", f"search.fitness={TOY}", "search.toy.fidelity=6.0",
                                 "search.rungs=[1, 4, 16]", "search.eta=2", "search.gallery=0", *sets])


@pytest.mark.slow
def test_runner_continues_promotions_from_checkpoints(tmp_path):
    res = run_search(_cfg(), target=str(BUNNY_SMALL), out=tmp_path / "run", executor="serial",
                     trials=10, population=4, seed=4)
    assert res.finished
    recs = res.records
    by_trial = {r["trial"]: r for r in recs}
    promos = [r for r in recs if r["kind"] == "promote"]
    assert promos and all(r["status"] == "ok" for r in recs)
    for r in promos:
        m = by_trial[r["member"]]
        assert r["seed"] == m["seed"] and r["labels"] == m["labels"]
        assert r["iterations"] == RUNGS[r["rung"]]
        assert r["result"]["resumed_from"] == RUNGS[r["rung"] - 1]  # continued, not restarted
        assert r["fitness"] == pytest.approx(toy(r["labels"], r["iterations"]))
    assert all(r["result"]["resumed_from"] == 0 for r in recs if r["kind"] != "promote")
    assert not (tmp_path / "run" / "checkpoints").exists(), "checkpoints are removed at the end"
    best = json.loads((tmp_path / "run" / "best_policy.json").read_text())
    top = [r for r in promos if r["rung"] == 2]
    want = min(top, key=lambda r: (r["fitness"], r["trial"]))
    assert best["rung"] == 2 and best["fitness"] == want["fitness"] and best["trial"] == want["member"]
    assert best["trials_done"] == 10


@pytest.mark.slow
def test_runner_resume_of_a_cut_journal_gives_the_same_journal(tmp_path):
    """A run stopped mid-rung (journal cut after a promotion was asked) resumes into the
    uninterrupted run's journal; the in-flight promotion is re-run from the checkpoint
    of the rung below, which is kept until the promotion is journaled."""
    ref = run_search(_cfg(), target=str(BUNNY_SMALL), out=tmp_path / "ref", executor="serial",
                     trials=10, population=4, seed=4)
    want = deterministic_view(ref.records, sort=False)
    kinds = [r["kind"] for r in ref.records]
    cut = kinds.index("promote") + 1  # cut just after the first promotion: keep its checkpoint
    out = tmp_path / "cut"
    run_search(_cfg(), target=str(BUNNY_SMALL), out=out, executor="serial", trials=10, population=4, seed=4)
    lines = (out / "journal.jsonl").read_text().splitlines(keepends=True)
    (out / "journal.jsonl").write_text("".join(lines[:cut - 1]))  # the promotion was in flight
    (out / "checkpoints").mkdir()
    m = ref.records[cut - 1]["member"]
    # the checkpoint the killed run would have left for the in-flight promotion
    (out / "checkpoints" / f"{m}-r0.ckpt").write_text(json.dumps(
        {"labels": ref.records[cut - 1]["labels"], "seed": ref.records[cut - 1]["seed"], "iterations": 1}))
    res = run_search(_cfg(), target=str(BUNNY_SMALL), out=out, executor="serial", trials=10, population=4,
                     seed=4, resume=True)
    assert deterministic_view(res.records, sort=False) == want


def test_runner_rejects_a_fitness_without_checkpoint_arguments(tmp_path):
    cfg = _cfg("search.fitness=tests_helpers_none:fn")
    with pytest.raises(InputError):
        run_search(cfg, target=str(BUNNY_SMALL), out=tmp_path / "x", executor="serial", trials=4, population=2)
    cfg = _cfg("search.fitness=autosynth.search.executors:resolve_fitness")
    with pytest.raises(InputError, match="checkpoint= and resume="):
        run_search(cfg, target=str(BUNNY_SMALL), out=tmp_path / "x", executor="serial", trials=4, population=2)
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_real_surrogate_promotion_equals_a_full_length_trial(tmp_path, data_dir):
    """With the real fitness, a promoted individual's fitness at the top rung is the
    fitness of an uninterrupted trial of that many iterations with its seed."""
    from autosynth.fitness import run_trial

    cfg = load_preset("smoke", ["threads=1", "search.rungs=[3, 6]", "search.eta=2", "fitness.num_shapes=8",
                                "target.rotations=4", "search.gallery=0"])
    res = run_search(cfg, target=str(BUNNY_SMALL), out=tmp_path / "run", executor="serial",
                     trials=4, population=2, seed=0)
    promos = [r for r in res.records if r["kind"] == "promote"]
    assert len(promos) == 2
    for p in promos:
        assert p["result"]["resumed_from"] == 3
        whole = run_trial(p["policy"], str(BUNNY_SMALL), load_preset(
            "smoke", ["threads=1", "fitness.iterations=6", "fitness.num_shapes=8", "target.rotations=4"]),
            seed=p["seed"])
        assert p["fitness"] == whole["fitness"]
    read_journal(tmp_path / "run" / "journal.jsonl")  # the journal with rung records validates


@pytest.mark.slow
def test_kill9_mid_rung_serial_resume_gives_the_uninterrupted_journal(tmp_path):
    """`autosynth search` with a rung schedule, SIGKILLed at random moments (inside
    rung-0 trials, promotions and journal writes) and resumed, ends with the journal of
    an uninterrupted run (serial executor)."""
    from tests.cli.test_search import assert_no_loss, kill_resume_cycles, run_cli, search_args

    def args(out, *extra):
        return search_args(out, "--set", "search.rungs=[1, 4, 16]", "--set", "search.eta=2",
                           "--set", "search.toy.fidelity=6.0", "--set", "search.gallery=0", *extra,
                           trials=12, work=150_000)

    ref = run_cli(*args(tmp_path / "ref"), timeout=300)
    assert ref.returncode == 0, ref.stderr
    want = read_journal(tmp_path / "ref" / "journal.jsonl").records
    assert sum(r["kind"] == "promote" for r in want) >= 4
    out = tmp_path / "killed"
    seen = kill_resume_cycles(out, args, seed=3, cycles=7, total=len(want))
    assert sum(0 < len(s) < len(want) for s in seen) >= 3, "kills must land mid-run"
    assert any(r["kind"] == "promote" for s in seen[:-1] for r in s), "a kill must land after a promotion"
    final = read_journal(out / "journal.jsonl").records
    assert deterministic_view(final, sort=False) == deterministic_view(want, sort=False)
    assert_no_loss(seen, final)
    for r in final:
        if r["kind"] == "promote":
            assert r["result"]["resumed_from"] == RUNGS[r["rung"] - 1]
    assert not (out / "checkpoints").exists()
