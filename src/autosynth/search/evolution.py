"""Algorithm 1 of the paper (evolutionary policy search), pure and in ask/tell form.

No I/O, no torch, no Ray: the object only decides *what to evaluate next* and learns
from the results it is told. A runner (`autosynth.search.driver`) owns the journal and
the executor.

Algorithm (paper, Sec. "Evolutionary Algorithm", Algorithm 1)
-------------------------------------------------------------
1. The initial population is ``population`` (k) random policies (trials ``0..k-1``).
2. Each later step draws two evaluated individuals of the population uniformly at
   random (tournament selection). The better one (lower fitness: the fitness is a loss)
   becomes the parent, an individual is removed (see ``removal``), the parent is copied
   and one of its operations is changed to a *different* label (mutation), and the
   child joins the population and is evaluated.
3. Stop after ``trials`` (M) individuals (initial ones included) have been evaluated.

Options
-------
``removal``
    ``loser`` (Algorithm 1, default): the tournament loser is removed.
    ``worst``: the worst evaluated individual of the whole population is removed.
    ``oldest``: the oldest individual (lowest trial number) is removed: regularized
    evolution (Real et al. 2019), more robust to lucky evaluations of noisy fitness.
``reevaluate``
    False (default): an individual's fitness is computed once and cached. True: both
    contestants of every tournament are re-evaluated (new seed) before they are
    compared, as Algorithm 1's step 2 literally reads; useful for noisy fitness. The
    re-evaluations are extra jobs (``kind == "reeval"``) that do not count towards M.

Asynchronous use
----------------
`ask` may be called again before earlier jobs are told (several workers). A child is
added to the population (as *pending*) when it is asked, so the population size
(pending members included) stays exactly k; tournaments only draw evaluated members
that are not already part of an unfinished tournament. `ask` returns None when nothing
can be issued until a result comes back.

Determinism
-----------
Every random draw of job ``t`` comes from ``seeding.rng(seed, "evolution", t)`` and the
population is always read sorted by trial number, so the job asked for trial ``t``
depends only on the seed and on the set of results told before it, never on timing or
on the order of an iterable. A run is replayed from its journal with `replay`.

Multi-fidelity (``rungs``)
-------------------------
With ``rungs`` (ascending training budgets, e.g. ``[500, 2000, 8000]``) and ``eta``,
every individual is first evaluated at ``rungs[0]`` and only the promising ones are
trained further, in the spirit of asynchronous successive halving (ASHA, Li et al.
2020): an individual evaluated at rung r is *promoted* to rung r+1 when it is among
the best ``floor(n_r / eta)`` of the ``n_r`` individuals told at rung r so far (ties by
trial number) and was not promoted before. `ask` issues pending promotions first,
highest rung first, and only then a new child, so the trial budget M still counts
individuals (rung-0 evaluations); promotions are extra jobs (``kind == "promote"``,
``member`` = the individual, ``rung``, ``iterations``) that continue the individual's
training from its checkpoint (the runner's business, not this object's). The run ends
when M individuals are told and no promotion is left. A tournament compares the two
contestants at the highest rung both have reached, so they are always compared at the
same fidelity; ``worst`` removal compares rung-0 fitness, which everybody has. The best
individual is the best one at the highest rung reached (`best`). A failed promotion
leaves the individual at its last rung (never promoted again). ``reevaluate`` cannot
be combined with rungs.

Failures
--------
A job told with ``fitness=None`` (or a non-finite value) is *failed*: a failed
individual is dropped from the population at once (never a parent) and the next child
fills its slot without a removal. A failed re-evaluation counts as +inf, so that
contestant loses. When no individual is left to breed from, a random policy is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import seeding

#: The eleven operations in canonical order (DESIGN.md, "Policy space").
DEFAULT_OPS: tuple[str, ...] = (
    "rotation", "translation", "scale", "shear_x", "shear_y", "shear_z",
    "stretch_x", "stretch_y", "stretch_z", "num_primitives", "truncation",
)

REMOVALS = ("loser", "worst", "oldest")
KINDS = ("init", "child", "reeval", "random", "promote")

Labels = tuple[int, ...]


@dataclass(frozen=True)
class LabelSpace:
    """The discrete space searched: ``len(ops)`` operations with ``levels`` labels each."""

    ops: tuple[str, ...] = DEFAULT_OPS
    levels: int = 9

    def __post_init__(self):
        if len(self.ops) < 1 or self.levels < 2:
            raise ValueError(f"need at least one op and two levels, got {len(self.ops)} ops, {self.levels} levels")

    @property
    def size(self) -> int:
        """Number of distinct policies, ``levels ** len(ops)``."""
        return self.levels ** len(self.ops)

    def random(self, rng: np.random.Generator) -> Labels:
        """A uniformly random label vector."""
        return tuple(int(v) for v in rng.integers(0, self.levels, size=len(self.ops)))

    def full_range(self) -> Labels:
        """Every operation at its largest label."""
        return (self.levels - 1,) * len(self.ops)

    def mutate(self, labels: Sequence[int], rng: np.random.Generator) -> Labels:
        """Copy of ``labels`` with exactly one operation changed to a different label."""
        out = list(labels)
        i = int(rng.integers(len(out)))
        new = int(rng.integers(self.levels - 1))
        out[i] = new if new < out[i] else new + 1
        return tuple(out)

    def check(self, labels: Sequence[int]) -> Labels:
        t = tuple(int(v) for v in labels)
        if len(t) != len(self.ops) or any(not 0 <= v < self.levels for v in t):
            raise ValueError(f"labels must be {len(self.ops)} integers in [0, {self.levels - 1}], got {list(labels)}")
        return t


def as_label_space(space: Any = None) -> LabelSpace:
    """Accept a `LabelSpace`, None (the default 11 x 9 space), an
    `autosynth.policy.SearchSpace` (its ``table`` maps op -> magnitudes), or any object
    with ``ops`` (or ``OPS``) and ``levels`` attributes."""
    if space is None:
        return LabelSpace()
    if isinstance(space, LabelSpace):
        return space
    table = getattr(space, "table", None)
    if isinstance(table, dict) and table:  # autosynth.policy.SearchSpace: op -> magnitudes
        return LabelSpace(tuple(str(o) for o in table), len(next(iter(table.values()))))
    ops = getattr(space, "ops", None) or getattr(space, "OPS", None)
    levels = getattr(space, "levels", None) or getattr(space, "num_levels", None) or 9
    if ops is None:
        raise TypeError(f"cannot read ops from search space {type(space).__name__}")
    if isinstance(ops, dict):
        ops = list(ops)
    if not isinstance(levels, int):
        levels = len(levels)
    return LabelSpace(tuple(str(o) for o in ops), int(levels))


@dataclass(frozen=True)
class Job:
    """One evaluation asked for.

    ``trial``: unique job number (the journal's ``trial``); ``kind``: ``init`` (random
    member of the initial population), ``child`` (mutation of ``parent``), ``reeval``
    (re-evaluation of member ``member``), ``random`` (baselines, refills) or
    ``promote`` (member ``member`` trained on to rung ``rung``); ``removed``: member
    removed from the population when this child was created. With a rung schedule
    every job carries its ``rung`` and training budget ``iterations`` (None without).
    """

    trial: int
    labels: Labels
    kind: str
    parent: int | None = None
    removed: int | None = None
    tournament: tuple[int, int] | None = None
    member: int | None = None
    rung: int | None = None
    iterations: int | None = None

    @property
    def counts(self) -> bool:
        """Whether the job is an individual counting towards the trial budget M."""
        return self.kind not in ("reeval", "promote")

    def to_dict(self) -> dict[str, Any]:
        d = {
            "trial": self.trial, "kind": self.kind, "labels": list(self.labels),
            "parent": self.parent, "removed": self.removed,
            "tournament": None if self.tournament is None else list(self.tournament),
            "member": self.member,
        }
        if self.rung is not None:
            d["rung"], d["iterations"] = self.rung, self.iterations
        return d


@dataclass
class Member:
    trial: int
    labels: Labels
    parent: int | None
    fitness: float | None = None  # None while pending (with rungs: the rung-0 fitness)
    evaluated: bool = False
    rungs: dict[int, float | None] = field(default_factory=dict)  # rung -> fitness told (None: failed)
    promoted: int = 0  # highest rung asked for (pending or told)

    def top_rung(self) -> int | None:
        """Highest rung with a finite fitness (None if none)."""
        ok = [r for r, f in self.rungs.items() if f is not None]
        return max(ok) if ok else None


@dataclass
class _Tournament:
    tid: int  # trial number of the first re-evaluation job
    pair: tuple[int, int]
    waiting: set[int] = field(default_factory=set)  # members whose re-evaluation is not told yet
    unasked: list[int] = field(default_factory=list)  # members whose re-evaluation is not asked yet
    fresh: dict[int, float] = field(default_factory=dict)


def _finite(f: Any) -> float | None:
    if f is None:
        return None
    try:
        v = float(f)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class Evolution:
    """Tournament-selection evolution over label vectors (Algorithm 1), ask/tell.

    Parameters: ``space`` (see `as_label_space`), ``population`` k >= 2, ``trials`` M >= k
    (individuals evaluated in total, initial population included), ``seed`` (the only
    source of randomness), ``removal`` in `REMOVALS`, ``reevaluate`` (see module doc).
    """

    name = "evolution"

    def __init__(self, space: Any = None, population: int = 6, trials: int = 16, seed: int = 0,
                 removal: str = "loser", reevaluate: bool = False, rungs: Sequence[int] | None = None,
                 eta: int = 3):
        self.space = as_label_space(space)
        self.rungs = check_rungs(rungs, eta)
        self.eta = int(eta)
        if self.rungs and reevaluate:
            raise ValueError("reevaluate cannot be combined with a rung schedule")
        if removal not in REMOVALS:
            raise ValueError(f"unknown removal {removal!r}; valid: {', '.join(REMOVALS)}")
        if int(population) < 2:
            raise ValueError(f"population must be at least 2 for a tournament, got {population}")
        if int(trials) < int(population):
            raise ValueError(f"population ({population}) is larger than the trial budget ({trials})")
        self.k, self.M, self.seed = int(population), int(trials), int(seed)
        self.removal, self.reevaluate = removal, bool(reevaluate)
        self.members: dict[int, Member] = {}
        self.history: dict[int, Member] = {}  # every individual ever created (also removed/failed)
        self.next_trial = 0
        self.issued = 0  # individuals (kind != reeval) asked so far
        self.told = 0  # individuals told so far
        self.vacancies = 0
        self.open: dict[int, _Tournament] = {}  # tid -> tournament
        self._job_tournament: dict[int, int] = {}  # reeval trial -> tid
        self.pending: dict[int, Job] = {}
        self.removed_log: list[tuple[int, int]] = []  # (trial of child, removed member)
        self._reissue: list[int] = []  # trial numbers lost on resume, asked again first

    # -- queries -----------------------------------------------------------------------
    def finished(self) -> bool:
        return self.told >= self.M and not self.pending and self._promotion() is None

    def _promotion(self) -> tuple[int, int] | None:
        """(member, rung it goes to) of the next promotion, highest rung first (ASHA)."""
        if not self.rungs:
            return None
        for r in range(len(self.rungs) - 2, -1, -1):
            told = [m for m in self.history.values() if r in m.rungs]
            best = sorted((m for m in told if m.rungs[r] is not None), key=lambda m: (m.rungs[r], m.trial))
            for m in best[:len(told) // self.eta]:
                if m.promoted <= r:
                    return m.trial, r + 1
        return None

    def _compare_at(self, pair: tuple[int, int]) -> dict[int, float | None]:
        """Fitness of both contestants at the highest rung both have reached."""
        if not self.rungs:
            return {m: self.members[m].fitness for m in pair}
        r = min(self.members[m].top_rung() for m in pair)
        return {m: self.members[m].rungs[r] for m in pair}

    def population_size(self) -> int:
        """Members in the population, pending ones included."""
        return len(self.members)

    def best(self) -> Member | None:
        """The best individual (at the highest rung reached, with a rung schedule)."""
        done = [m for m in self.history.values() if m.evaluated and m.fitness is not None]
        if not done:
            return None
        if self.rungs:
            top = max(m.top_rung() for m in done)
            return min((m for m in done if m.top_rung() == top), key=lambda m: (m.rungs[top], m.trial))
        return min(done, key=lambda m: (m.fitness, m.trial))

    # -- ask ---------------------------------------------------------------------------
    def _new_trial(self) -> int:
        if self._reissue:
            return self._reissue.pop(0)
        t = self.next_trial
        self.next_trial += 1
        return t

    def ask(self) -> Job | None:
        """The next job to evaluate, or None when nothing can be issued before a `tell`."""
        # continue an open tournament whose re-evaluations are not all asked
        for tour in sorted(self.open.values(), key=lambda t: t.tid):
            if tour.unasked:
                m = tour.unasked.pop(0)
                return self._issue(Job(self._new_trial(), self.members[m].labels, "reeval", member=m,
                                       tournament=tour.pair), tid=tour.tid)
            if not tour.waiting and tour.fresh.keys() >= set(tour.pair) and self.issued < self.M:
                return self._close_tournament(tour)
        promo = self._promotion()
        if promo is not None:
            m, r = promo
            self.history[m].promoted = r
            return self._issue(Job(self._new_trial(), self.history[m].labels, "promote", member=m,
                                   rung=r, iterations=self.rungs[r]))
        if self.issued >= self.M:
            return None
        if self.issued < self.k:
            t = self._new_trial()
            return self._issue(Job(t, self.space.random(self._rng(t)), "init", **self._rung0()))
        locked = {m for tour in self.open.values() for m in tour.pair}
        cands = sorted(m.trial for m in self.members.values()
                       if m.evaluated and m.fitness is not None and m.trial not in locked)
        if len(cands) >= 2:
            t = self._new_trial()
            g = self._rng(t)
            i, j = (int(v) for v in g.choice(len(cands), size=2, replace=False))
            pair = (cands[i], cands[j])
            if self.reevaluate:
                tour = _Tournament(tid=t, pair=pair, waiting=set(pair), unasked=[pair[1]])
                self.open[t] = tour
                return self._issue(Job(t, self.members[pair[0]].labels, "reeval", member=pair[0],
                                       tournament=pair), tid=t)
            return self._make_child(t, g, pair, self._compare_at(pair))
        if not self.pending and not self.open:
            t = self._new_trial()
            g = self._rng(t)
            if len(cands) == 1 and self.vacancies > 0:  # nobody to compete with: breed the survivor
                parent = self.members[cands[0]]
                child = self.space.mutate(parent.labels, g)
                self.vacancies -= 1
                return self._issue(Job(t, child, "child", parent=parent.trial, **self._rung0()))
            self.vacancies = max(0, self.vacancies - 1)
            return self._issue(Job(t, self.space.random(g), "random", **self._rung0()))
        return None

    def _rng(self, t: int) -> np.random.Generator:
        return seeding.rng(self.seed, "evolution", t)

    def _rung0(self) -> dict[str, int]:
        return {"rung": 0, "iterations": self.rungs[0]} if self.rungs else {}

    def _close_tournament(self, tour: _Tournament) -> Job:
        del self.open[tour.tid]
        t = self._new_trial()
        fit = {m: tour.fresh[m] for m in tour.pair}
        return self._make_child(t, self._rng(t), tour.pair, fit)

    def _make_child(self, t: int, g: np.random.Generator, pair: tuple[int, int],
                    fit: dict[int, float | None]) -> Job:
        a, b = pair
        fa = math.inf if fit[a] is None else fit[a]
        fb = math.inf if fit[b] is None else fit[b]
        winner, loser = (a, b) if (fa, a) <= (fb, b) else (b, a)
        if math.isinf(fit[winner] if fit[winner] is not None else math.inf):
            # both contestants failed their re-evaluation: drop both, refill at random
            for m in pair:
                self._drop(m)
            self.vacancies = max(0, self.vacancies - 1)
            return self._issue(Job(t, self.space.random(g), "random", tournament=pair, **self._rung0()))
        child = self.space.mutate(self.members[winner].labels, g)
        removed = None
        if self.vacancies > 0:
            self.vacancies -= 1
        else:
            if self.removal == "loser":
                removed = loser
            else:
                # members of other unfinished tournaments are not removable (they are contestants)
                locked = {m for tour in self.open.values() for m in tour.pair} - set(pair)
                free = [m for m in self.members.values() if m.evaluated and m.trial not in locked]
                if self.removal == "worst":
                    removed = max(free, key=lambda m: (math.inf if m.fitness is None else m.fitness, m.trial)).trial
                else:  # oldest
                    removed = min(m.trial for m in free)
            self._drop(removed)
            self.removed_log.append((t, removed))
        return self._issue(Job(t, child, "child", parent=winner, removed=removed, tournament=pair,
                               **self._rung0()))

    def _drop(self, m: int) -> None:
        self.members.pop(m, None)

    def _issue(self, job: Job, tid: int | None = None) -> Job:
        self.pending[job.trial] = job
        if job.kind == "reeval":
            self._job_tournament[job.trial] = tid
        elif job.kind == "promote":
            pass
        else:
            self.issued += 1
            mem = Member(job.trial, job.labels, job.parent)
            self.members[job.trial] = mem
            self.history[job.trial] = mem
        return job

    # -- tell --------------------------------------------------------------------------
    def tell(self, trial: int, fitness: float | None) -> None:
        """Report the fitness (a loss, lower is better) of job ``trial``; None/NaN = failed."""
        if trial not in self.pending:
            raise KeyError(f"trial {trial} was not asked or was already told")
        job = self.pending.pop(trial)
        f = _finite(fitness)
        if job.kind == "promote":
            self.history[job.member].rungs[job.rung] = f
            return
        if job.kind == "reeval":
            tid = self._job_tournament[trial]
            tour = self.open.get(tid)
            if tour is not None:
                tour.waiting.discard(job.member)
                tour.fresh[job.member] = f
            mem = self.members.get(job.member)
            if mem is not None and f is not None:
                mem.fitness = f
            return
        self.told += 1
        mem = self.history[trial]
        mem.fitness, mem.evaluated = f, True
        if self.rungs:
            mem.rungs[0] = f
        if f is None and trial in self.members:
            self._drop(trial)
            self.vacancies += 1

    # -- replay ------------------------------------------------------------------------
    def replay(self, records: Iterable[dict[str, Any]]) -> None:
        """Rebuild the state from journal records (in journal order) of a fresh object.

        Each record needs ``trial``, ``kind``, ``labels``, ``parent``, ``removed``,
        ``tournament``, ``member`` and ``fitness`` (None when failed). Trials that were
        asked but never recorded (in flight when the run stopped) are asked again, with
        their own trial number, before new ones.
        """
        if self.next_trial or self.pending:
            raise RuntimeError("replay needs a fresh object")
        seen: set[int] = set()
        for t, r in journal_trials(records, seen):
            kind = r["kind"]
            labels = self.space.check(r["labels"])
            pair = tuple(r["tournament"]) if r.get("tournament") else None
            f = _finite(r.get("fitness"))
            if kind == "promote":
                if not self.rungs:
                    raise ValueError(f"trial {t} is a promotion but this search has no rung schedule")
                m, rung = int(r["member"]), int(r["rung"])
                if m not in self.history or not 0 < rung < len(self.rungs):
                    raise ValueError(f"trial {t} promotes unknown member {m} or to unknown rung {rung}")
                self.history[m].promoted = max(self.history[m].promoted, rung)
                job = Job(t, labels, "promote", member=m, rung=rung, iterations=self.rungs[rung])
                self.pending[t] = job
                self.tell(t, f)
            elif kind == "reeval":
                m = int(r["member"])
                tid = None
                for tour in self.open.values():
                    if tour.pair == pair and m in tour.waiting:
                        tid = tour.tid
                if tid is None:
                    tid = t
                    self.open[tid] = _Tournament(tid=tid, pair=pair, waiting=set(pair), unasked=[])
                tour = self.open[tid]
                job = Job(t, labels, "reeval", member=m, tournament=pair)
                self.pending[t] = job
                self._job_tournament[t] = tid
                self.tell(t, f)
            else:
                if kind == "child" and pair is not None and self.reevaluate:
                    for tid, tour in list(self.open.items()):
                        if tour.pair == pair:
                            del self.open[tid]
                removed = r.get("removed")
                if removed is not None:
                    self._drop(int(removed))
                    self.removed_log.append((t, int(removed)))
                elif kind in ("child", "random") and self.vacancies > 0:
                    self.vacancies -= 1
                job = Job(t, labels, kind, parent=r.get("parent"), removed=removed, tournament=pair,
                          **self._rung0())
                self._issue(job)
                self.tell(t, f)
            self.next_trial = max(self.next_trial, t + 1)
        self._reissue = sorted(set(range(self.next_trial)) - seen)
        # tournaments whose re-evaluations were lost: ask the missing ones again
        for tour in self.open.values():
            tour.unasked = [m for m in tour.pair if m in tour.waiting and m in self.members]
            tour.waiting = set(tour.unasked)


def journal_trials(records: Iterable[dict[str, Any]], seen: set[int]) -> Iterator[tuple[int, dict[str, Any]]]:
    """Journal ``records`` in order as ``(trial number, record)``, each trial number added to
    ``seen``; `ValueError` when a trial number appears twice (a strategy's ``replay``)."""
    for r in records:
        t = int(r["trial"])
        if t in seen:
            raise ValueError(f"trial {t} appears twice in the journal")
        seen.add(t)
        yield t, r


def check_rungs(rungs: Sequence[int] | None, eta: int = 3) -> tuple[int, ...]:
    """Validate a rung schedule: None/empty (single fidelity) or ascending positive
    integers; ``eta`` >= 2. Returns the rungs as a tuple (empty: no schedule)."""
    if rungs is None or (isinstance(rungs, (list, tuple)) and len(rungs) == 0):
        return ()
    if not isinstance(rungs, (list, tuple)):
        raise ValueError(f"rungs must be a list of training budgets, got {rungs!r}")
    try:
        out = tuple(int(v) for v in rungs)
    except (TypeError, ValueError):
        raise ValueError(f"rungs must be integers, got {list(rungs)!r}") from None
    if any(v < 1 for v in out) or any(b <= a for a, b in zip(out, out[1:])):
        raise ValueError(f"rungs must be positive and strictly ascending, got {list(out)}")
    if isinstance(eta, bool) or int(eta) != eta or int(eta) < 2:
        raise ValueError(f"eta (promotion ratio) must be an integer >= 2, got {eta!r}")
    return out if len(out) > 1 else ()
