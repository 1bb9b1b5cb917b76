"""Search strategies behind one ask/tell interface, in a registry users may extend.

``evolution``  Algorithm 1 (`autosynth.search.evolution.Evolution`); with
               ``search.rungs`` (and ``search.eta``) multi-fidelity: successive-halving
               promotions of the promising individuals to longer training budgets.
``random``     the paper's *no-feedback* baseline: M uniformly random policies.
``full-range`` every operation at its largest label, evaluated M times with M seeds
               (the same budget; the spread of its fitness is the noise level).

A strategy is any object with ``ask() -> Job | None``, ``tell(trial, fitness)``,
``replay(records)``, ``finished() -> bool``, ``best()`` and a ``history`` dict of
`Member`; register a factory ``(space, search_cfg, seed) -> strategy`` with
`register_strategy`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from .. import seeding
from ..errors import InputError
from .evolution import REMOVALS, Evolution, Job, Member, _finite, as_label_space, check_rungs, journal_trials


class _Independent:
    """Strategies whose jobs do not depend on any result (baselines)."""

    name = "independent"

    def __init__(self, space: Any = None, trials: int = 16, seed: int = 0):
        self.space = as_label_space(space)
        if int(trials) < 1:
            raise ValueError(f"trials must be at least 1, got {trials}")
        self.M, self.seed = int(trials), int(seed)
        self.history: dict[int, Member] = {}
        self.pending: dict[int, Job] = {}
        self.next_trial = 0
        self.told = 0
        self._reissue: list[int] = []

    def labels_for(self, trial: int):  # pragma: no cover - abstract
        raise NotImplementedError

    def ask(self) -> Job | None:
        if self._reissue:
            t = self._reissue.pop(0)
        elif self.next_trial < self.M:
            t = self.next_trial
            self.next_trial += 1
        else:
            return None
        job = Job(t, self.labels_for(t), "random")
        self.pending[t] = job
        self.history[t] = Member(t, job.labels, None)
        return job

    def tell(self, trial: int, fitness: float | None) -> None:
        if trial not in self.pending:
            raise KeyError(f"trial {trial} was not asked or was already told")
        self.pending.pop(trial)
        m = self.history[trial]
        m.fitness, m.evaluated = _finite(fitness), True
        self.told += 1

    def finished(self) -> bool:
        return self.told >= self.M and not self.pending

    def best(self) -> Member | None:
        done = [m for m in self.history.values() if m.evaluated and m.fitness is not None]
        return min(done, key=lambda m: (m.fitness, m.trial)) if done else None

    def replay(self, records: Iterable[dict[str, Any]]) -> None:
        seen: set[int] = set()
        for t, r in journal_trials(records, seen):
            labels = self.space.check(r["labels"])
            self.history[t] = Member(t, labels, None, _finite(r.get("fitness")), True)
            self.told += 1
            self.next_trial = max(self.next_trial, t + 1)
        self._reissue = sorted(set(range(self.next_trial)) - seen)


class RandomSearch(_Independent):
    """No-feedback baseline: trial ``t`` is a uniformly random policy drawn from (seed, t)."""

    name = "random"

    def labels_for(self, trial: int):
        return self.space.random(seeding.rng(self.seed, "random", trial))


class FullRange(_Independent):
    """Full-range baseline: every trial evaluates the all-largest-labels policy (own seed)."""

    name = "full-range"

    def labels_for(self, trial: int):
        return self.space.full_range()


Factory = Callable[[Any, dict, int], Any]
STRATEGIES: dict[str, Factory] = {}


def register_strategy(name: str) -> Callable[[Factory], Factory]:
    """Decorator registering a strategy factory ``(space, search_cfg, seed) -> strategy``."""

    def deco(fn: Factory) -> Factory:
        STRATEGIES[name] = fn
        return fn

    return deco


@register_strategy("evolution")
def _evolution(space, cfg, seed):
    return Evolution(space, population=int(cfg["population"]), trials=int(cfg["trials"]), seed=seed,
                     removal=str(cfg.get("removal", "loser")), reevaluate=bool(cfg.get("reevaluate", False)),
                     rungs=cfg.get("rungs"), eta=cfg.get("eta", 3))


@register_strategy("random")
def _random(space, cfg, seed):
    return RandomSearch(space, trials=int(cfg["trials"]), seed=seed)


@register_strategy("full-range")
def _full_range(space, cfg, seed):
    return FullRange(space, trials=int(cfg["trials"]), seed=seed)


def check_search_config(cfg: dict[str, Any]) -> None:
    """Raise `InputError` for an unknown strategy/removal or an impossible budget."""
    name = cfg.get("strategy")
    if name not in STRATEGIES:
        raise InputError(f"unknown strategy {name!r}; valid strategies: {', '.join(sorted(STRATEGIES))}")
    try:
        trials, pop = int(cfg["trials"]), int(cfg["population"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"search.trials and search.population must be integers, got "
                         f"{cfg.get('trials')!r}, {cfg.get('population')!r}") from None
    if trials < 1:
        raise InputError(f"search.trials must be at least 1, got {trials}")
    if name == "evolution":
        if pop < 2:
            raise InputError(f"search.population must be at least 2 (a tournament needs two), got {pop}")
        if pop > trials:
            raise InputError(f"population ({pop}) is larger than the trial budget ({trials}): "
                             f"raise --trials or lower --population")
        if cfg.get("removal", "loser") not in REMOVALS:
            raise InputError(f"unknown search.removal {cfg.get('removal')!r}; valid: {', '.join(REMOVALS)}")
    try:
        rungs = check_rungs(cfg.get("rungs"), cfg.get("eta", 3))
    except ValueError as e:
        raise InputError(f"search.rungs / search.eta: {e}") from None
    if rungs and name != "evolution":
        raise InputError(f"search.rungs (multi-fidelity) needs search.strategy evolution, got {name!r}")
    if rungs and cfg.get("reevaluate"):
        raise InputError("search.rungs cannot be combined with search.reevaluate")


def make_strategy(space: Any, cfg: dict[str, Any], seed: int):
    """Build the strategy named by ``cfg["strategy"]`` (the config's ``search`` section)."""
    check_search_config(cfg)
    return STRATEGIES[cfg["strategy"]](space, cfg, int(seed))
