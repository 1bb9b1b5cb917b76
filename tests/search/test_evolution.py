"""Algorithm 1 (pure ask/tell core) and the baselines, on the closed-form toy fitness."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from autosynth import seeding
from autosynth.errors import InputError
from autosynth.search.evolution import Evolution, LabelSpace
from autosynth.search.strategies import FullRange, RandomSearch, check_search_config, make_strategy
from tests.support.paths import REPO
from tests.support.toy import DEFAULT_OPTIMUM, closed_form


def f(labels):
    return closed_form(labels, DEFAULT_OPTIMUM)


def record(job, fit):
    d = job.to_dict()
    d["fitness"] = fit
    return d


def drive_serial(strat, fitness=f, stop_after=None, on_ask=None):
    """Serial loop; returns the journal (records in tell order)."""
    recs = []
    while not strat.finished():
        job = strat.ask()
        assert job is not None, "serial loop must never stall"
        if on_ask:
            on_ask(strat, job)
        fit = fitness(job.labels)
        strat.tell(job.trial, fit)
        recs.append(record(job, fit))
        if stop_after is not None and len(recs) >= stop_after:
            break
    return recs


def drive_async(strat, workers, seed, fitness=f, on_ask=None, stop_after=None):
    """Several jobs in flight, finishing in a random order."""
    g = np.random.default_rng(seed)
    inflight, recs = [], []
    while not strat.finished():
        while len(inflight) < workers:
            job = strat.ask()
            if job is None:
                break
            if on_ask:
                on_ask(strat, job)
            inflight.append(job)
        assert inflight, "stalled with nothing in flight"
        job = inflight.pop(int(g.integers(len(inflight))))
        fit = fitness(job.labels)
        strat.tell(job.trial, fit)
        recs.append(record(job, fit))
        if stop_after is not None and len(recs) >= stop_after:
            break
    return recs


def trials_to_optimum(strat, cap):
    t = 0
    while t < cap:
        job = strat.ask()
        v = f(job.labels)
        strat.tell(job.trial, v)
        t += 1
        if v == 0:
            return t
    return cap


def test_evolution_beats_random_median_of_20_seeds():
    cap = 1500
    evo, rnd = [], []
    for s in range(20):
        evo.append(trials_to_optimum(Evolution(None, population=8, trials=cap, seed=s), cap))
        rnd.append(trials_to_optimum(RandomSearch(None, trials=cap, seed=s), cap))
    assert np.median(evo) < np.median(rnd)
    assert np.median(evo) < cap  # evolution really reaches the optimum
    assert sum(v < cap for v in evo) >= 15


@pytest.mark.parametrize("removal", ["loser", "worst", "oldest"])
@pytest.mark.parametrize("workers", [1, 3])
def test_algorithm1_invariants(removal, workers):
    k, M = 6, 80
    evo = Evolution(LabelSpace(), population=k, trials=M, seed=7, removal=removal)
    checked = {"children": 0}

    def on_ask(strat, job):
        if job.kind == "init":
            assert job.trial < k and job.parent is None
            return
        assert job.kind == "child"
        parent = strat.history[job.parent]
        diff = [a != b for a, b in zip(parent.labels, job.labels)]
        assert sum(diff) == 1, "child must differ from its parent in exactly one label"
        a, b = job.tournament
        assert job.parent in (a, b) and a != b
        fa, fb = strat.history[a].fitness, strat.history[b].fitness
        assert strat.history[job.parent].fitness == min(fa, fb)
        if removal == "loser":
            assert job.removed == (b if job.parent == a else a)
        assert job.removed not in strat.members and job.removed is not None
        assert strat.population_size() == k, "population size must stay constant"
        checked["children"] += 1

    if workers == 1:
        recs = drive_serial(evo, on_ask=on_ask)
    else:
        recs = drive_async(evo, workers, seed=1, on_ask=on_ask)
    assert len(recs) == M and sorted(r["trial"] for r in recs) == list(range(M))
    assert checked["children"] == M - k
    assert evo.population_size() == k


def test_worst_and_oldest_remove_the_right_member():
    for removal in ("worst", "oldest"):
        evo = Evolution(None, population=5, trials=40, seed=3, removal=removal)
        while not evo.finished():
            before = {t: m.fitness for t, m in evo.members.items()}
            job = evo.ask()
            if job.kind == "child":
                if removal == "worst":
                    assert before[job.removed] == max(before.values())
                else:
                    assert job.removed == min(before)
            evo.tell(job.trial, f(job.labels))


def test_mutation_is_uniform_over_other_labels():
    space = LabelSpace()
    g = seeding.rng(0, "mut")
    base = (4,) * 11
    ops = np.zeros(11)
    new = np.zeros(9)
    for _ in range(4000):
        c = space.mutate(base, g)
        (i,) = [j for j in range(11) if c[j] != base[j]]
        ops[i] += 1
        new[c[i]] += 1
    assert new[4] == 0
    assert ops.min() > 4000 / 11 * 0.75 and new[[0, 1, 2, 3, 5, 6, 7, 8]].min() > 4000 / 8 * 0.8


def test_same_seed_same_run_and_seeds_differ():
    a = drive_serial(Evolution(None, 6, 40, seed=11))
    b = drive_serial(Evolution(None, 6, 40, seed=11))
    c = drive_serial(Evolution(None, 6, 40, seed=12))
    assert a == b
    assert a != c


def _noisy_serial(strat, noise=0.5):
    """Serial loop whose fitness has seeded Gaussian noise, drawn per trial number (the
    way a trial's seed is): a re-evaluation of the same labels gets a fresh value, and a
    resumed run evaluates trial t with the same noise as the uninterrupted run."""
    recs = []
    while not strat.finished():
        job = strat.ask()
        assert job is not None, "serial loop must never stall"
        fit = f(job.labels) + noise * float(seeding.rng(99, "noise", job.trial).standard_normal())
        strat.tell(job.trial, fit)
        recs.append(record(job, fit))
    return recs


@pytest.mark.parametrize("reevaluate", [False, True])
def test_serial_replay_continues_exactly(reevaluate):
    full = _noisy_serial(Evolution(None, 5, 30, seed=4, reevaluate=reevaluate))
    # the noise is real: it changes the run (tournaments decided on noisy values)
    assert full != _noisy_serial(Evolution(None, 5, 30, seed=4, reevaluate=reevaluate), noise=0.0)
    if reevaluate:  # and a re-evaluation differs from the member's first evaluation
        first = {r["trial"]: r["fitness"] for r in full if r["kind"] != "reeval"}
        again = [(r["member"], r["fitness"]) for r in full if r["kind"] == "reeval"]
        assert again and all(first[m] != v for m, v in again)
    for cut in range(1, len(full)):  # every cut, mid-tournament ones included
        ev = Evolution(None, 5, 30, seed=4, reevaluate=reevaluate)
        ev.replay(full[:cut])
        rest = _noisy_serial(ev)
        assert full[:cut] + rest == full, f"cut at {cut}"


def test_reevaluate_issues_two_reevaluations_per_tournament():
    calls = []

    def noisy(lab):
        calls.append(lab)
        return f(lab) + 0.1 * len(calls) % 3

    ev = Evolution(None, 4, 20, seed=2, reevaluate=True)
    recs = drive_serial(ev, noisy)
    kinds = [r["kind"] for r in recs]
    assert kinds.count("init") + kinds.count("child") == 20
    assert kinds.count("reeval") == 2 * kinds.count("child")
    for r in recs:
        if r["kind"] == "child":
            # parent is the contestant with the lower fresh value
            fresh = {x["member"]: x["fitness"] for x in recs if x["kind"] == "reeval"
                     and x["tournament"] == r["tournament"] and x["trial"] < r["trial"]}
            assert fresh[r["parent"]] == min(fresh[m] for m in r["tournament"])


def test_async_replay_of_a_partial_journal_loses_nothing():
    full = drive_async(Evolution(None, 6, 50, seed=9), workers=3, seed=5, stop_after=23)
    ev = Evolution(None, 6, 50, seed=9)
    ev.replay(full)
    rest = drive_async(ev, workers=3, seed=6)
    trials = [r["trial"] for r in full + rest]
    assert sorted(trials) == list(range(50)), "every trial number exactly once"
    assert ev.population_size() == 6


def test_failures_are_never_parents_and_search_completes():
    bad = set()

    def flaky(lab):
        if hash(lab) % 4 == 0:
            bad.add(lab)
            return float("nan")
        return f(lab)

    for workers in (1, 2):
        ev = Evolution(None, 4, 60, seed=1)
        parents = []
        recs = drive_async(ev, workers, seed=0, fitness=flaky,
                           on_ask=lambda s, j: parents.append(j.parent) if j.parent is not None else None)
        failed = {r["trial"] for r in recs if not (r["fitness"] is not None and math.isfinite(r["fitness"]))}
        assert failed, "the fixture must produce failures"
        assert not failed & set(parents)
        assert len([r for r in recs if r["kind"] != "reeval"]) == 60


def test_all_failures_fall_back_to_random_policies():
    ev = Evolution(None, 3, 12, seed=0)
    recs = drive_serial(ev, fitness=lambda lab: None)
    assert len(recs) == 12 and all(r["fitness"] is None for r in recs)
    assert {r["kind"] for r in recs} <= {"init", "random"}
    assert ev.best() is None


def test_baselines():
    fr = drive_serial(FullRange(None, trials=5, seed=0))
    assert [r["labels"] for r in fr] == [[8] * 11] * 5
    rs = drive_serial(RandomSearch(None, trials=30, seed=0))
    assert len({tuple(r["labels"]) for r in rs}) == 30
    ev = RandomSearch(None, trials=30, seed=0)
    ev.replay(rs[:10])
    assert rs[:10] + drive_serial(ev) == rs


def test_validation():
    with pytest.raises(ValueError, match="larger than the trial budget"):
        Evolution(None, population=10, trials=5)
    with pytest.raises(ValueError, match="unknown removal"):
        Evolution(None, removal="best")
    base = {"strategy": "evolution", "population": 6, "trials": 16, "removal": "loser"}
    check_search_config(base)
    with pytest.raises(InputError, match="unknown strategy 'annealing'.*evolution, full-range, random"):
        check_search_config({**base, "strategy": "annealing"})
    with pytest.raises(InputError, match="larger than the trial budget"):
        check_search_config({**base, "population": 20})
    with pytest.raises(InputError, match="unknown search.removal"):
        check_search_config({**base, "removal": "x"})
    assert make_strategy(None, {**base, "strategy": "random"}, 0).name == "random"
    ev = Evolution(None, 3, 5, seed=0)
    with pytest.raises(KeyError):
        ev.tell(0, 1.0)
    with pytest.raises(ValueError, match="appears twice"):
        Evolution(None, 3, 5).replay([{"trial": 0, "kind": "init", "labels": [0] * 11, "fitness": 1.0}] * 2)


def test_label_moves_match_the_policy_module():
    from autosynth.policy import OPS, Policy, SearchSpace
    from autosynth.search.evolution import as_label_space

    space = as_label_space(SearchSpace())
    assert space.ops == OPS and space.levels == 9 and space.size == 9 ** 11
    for s in range(50):
        a, b = seeding.rng(s, "m"), seeding.rng(s, "m")
        lab = space.random(a)
        assert lab == Policy.random(b).labels
        assert space.mutate(lab, a) == Policy(lab).mutate(b).labels
    assert space.full_range() == Policy.full_range().labels


GOLDEN = REPO / "tests" / "golden" / "evolution_journal.json"


def _golden_runs():
    """Three seeded runs on the closed-form toy fitness: Algorithm 1 serially; regularized
    evolution with re-evaluation (seeded noise) and 3 jobs in flight finishing in a seeded
    random order; a multi-fidelity run (rungs, promotions)."""
    def noisy(lab, trial):
        return f(lab) + 0.5 * float(seeding.rng(7, "golden-noise", trial).standard_normal())

    def serial(strat, fitness):
        recs = []
        while not strat.finished():
            job = strat.ask()
            fit = fitness(job)
            strat.tell(job.trial, fit)
            recs.append(record(job, fit))
        return recs

    def in_flight(strat, fitness, workers, order_seed):
        g, inflight, recs = np.random.default_rng(order_seed), [], []
        while not strat.finished():
            while len(inflight) < workers and (job := strat.ask()) is not None:
                inflight.append(job)
            job = inflight.pop(int(g.integers(len(inflight))))
            fit = fitness(job)
            strat.tell(job.trial, fit)
            recs.append(record(job, fit))
        return recs

    return {
        "serial_loser": serial(Evolution(None, population=6, trials=40, seed=3), lambda j: f(j.labels)),
        "async_oldest_reevaluate": in_flight(Evolution(None, population=5, trials=30, seed=8, removal="oldest",
                                                       reevaluate=True), lambda j: noisy(j.labels, j.trial), 3, 1),
        "serial_rungs": serial(Evolution(None, population=4, trials=16, seed=5, rungs=[2, 6, 18], eta=2),
                               lambda j: f(j.labels) + 8.0 / math.sqrt(j.iterations)),
    }


def test_evolution_matches_the_golden_journal():
    """Guards against a silent change of the search's behaviour: the jobs asked (trial,
    kind, labels, parent, removed, tournament, member, rung) and the values told in three
    seeded runs must equal tests/golden/evolution_journal.json record for record.

    A deliberate change of the algorithm or of its random streams changes this file:
    regenerate it with ``AUTOSYNTH_REGEN_GOLDEN=1 pytest tests/search/test_evolution.py -k golden``
    and commit it with the change, saying why the journal moved.
    """
    import json

    runs = json.loads(json.dumps(_golden_runs()))  # tuples -> lists, as in the file
    if os.environ.get("AUTOSYNTH_REGEN_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        body = ",\n".join(f"  {json.dumps(k)}: [\n" + ",\n".join("    " + json.dumps(r) for r in v) + "\n  ]"
                          for k, v in runs.items())
        GOLDEN.write_text("{\n" + body + "\n}\n")
    want = json.loads(GOLDEN.read_text())
    assert want.keys() == runs.keys()
    for name, recs in runs.items():
        assert len(recs) == len(want[name]), name
        for got, exp in zip(recs, want[name]):
            assert got == exp, f"{name}: trial {exp['trial']} differs from the golden journal"


@pytest.mark.parametrize("removal", ["loser", "oldest"])
def test_async_reevaluate_completes_and_resumes(removal):
    noisy = lambda lab: f(lab) + (hash(lab) % 7) * 0.01  # noqa: E731
    ev = Evolution(None, 5, 40, seed=3, reevaluate=True, removal=removal)
    part = drive_async(ev, workers=3, seed=2, fitness=noisy, stop_after=31)
    ev2 = Evolution(None, 5, 40, seed=3, reevaluate=True, removal=removal)
    ev2.replay(part)
    rest = drive_async(ev2, workers=3, seed=4, fitness=noisy)
    recs = part + rest
    ind = [r for r in recs if r["kind"] != "reeval"]
    assert len(ind) == 40 and len({r["trial"] for r in recs}) == len(recs)
    for r in ind:
        if r["kind"] == "child":
            assert sum(a != b for a, b in zip(ev2.history[r["parent"]].labels, r["labels"])) == 1
