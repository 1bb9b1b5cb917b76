"""A fitness trial's settings, read from a preset once and checked once.

`read_settings` turns a loaded config (the preset YAML, then ``--set``) into a frozen
`TrialSettings`: the ``fitness`` section as typed fields (`FitnessOptions`), the target,
D_syn's generator settings with the search space parsed (`autosynth.policy.load_space`), the
surrogate's sizes or, for eq. 1, the registration network's, the trial's thread count and the
config's hash. Every other module of the trial takes these fields; none reads the config dict
again. A bad key fails here, with an `InputError` that names it, before any long work.

The checkpoint key of a trial (`surrogate_checkpoint_key`, `registration_checkpoint_key`) is
the settings that change a trial's numbers: ``NOT_IN_KEY`` declares the fitness keys that do
not (the budget, which a continued trial may raise) and ``ELIDED_AT_DEFAULT`` those that enter
only when set away from their default, so that checkpoints of earlier versions, written before
the key existed, still match.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .. import labels
from ..config import config_hash
from ..device import available_cores
from ..errors import InputError
from ..policy import SearchSpace, load_space

#: fitness.score: target (the paper's surrogate value, D_tgt's Chamfer x1e3), relative (D_tgt's Chamfer over the
#: held-out shapes'), holdout (the held-out shapes' Chamfer alone: a control that never sees the target, for
#: measuring what the others are worth; never a preset's default), registration (eq. 1 of the paper: the
#: registration network trained on D_syn(P), scored on views of the target; `autosynth.fitness.registration`)
SCORES = ("target", "relative", "holdout", "registration")
LR_SCHEDULES = ("constant", "cosine")

#: ``fitness.registration`` keys and their defaults
REGISTRATION_DEFAULTS: dict[str, Any] = {
    "net": "bpnet",         # the registration network trained (registration.<net> of the preset)
    "views": 64,            # partial views of the target scored
    "max_error_deg": 30.0,  # theta of the score: mean of min(rotation error, theta) / theta
    "workers": 0,           # DataLoader processes making training pairs (0: in the trial's process)
}

#: the surrogate training's arithmetic: raised when a change of kernels changes its roundings
#: (2: the fused EdgeConv / batch-norm passes of 2026-12-24), so that a checkpoint written
#: under another one is trained again instead of continued with different sums
ARITHMETIC = 2

#: fitness keys that never change a surrogate trial's numbers up to its last iteration: a
#: checkpoint continues to a longer budget; the registration options are eq. 1's alone
NOT_IN_KEY = frozenset({"iterations", "registration"})
#: fitness keys that enter a surrogate trial's checkpoint key only away from these defaults
#: (checkpoints written before the key existed keep matching); the schedule's keys and the
#: tail spacing enter only where they act: a decaying schedule, a tail of more than one score
ELIDED_AT_DEFAULT: dict[str, Any] = {"crn": False, "ema": 0.0, "repeats": 1, "holdout": 0, "score": "target",
                                     "tail": 1}
#: the fitness keys a registration trial reads besides its own section (others are the surrogate's)
REGISTRATION_FITNESS_KEYS = ("num_shapes", "tail", "tail_every", "crn", "repeats", "score", "registration")


# ----------------------------------------------------------------------------- checks
def _section(config: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    sec = config.get(name)
    if not isinstance(sec, Mapping):
        raise InputError(f"config has no {name!r} section (is it a preset of this version?)")
    return sec


def _pos_int(sec: Mapping[str, Any], key: str, where: str, minimum: int = 1) -> int:
    try:
        v = int(sec[key])
    except KeyError:
        raise InputError(f"config lacks {where}.{key}") from None
    except (TypeError, ValueError):
        raise InputError(f"{where}.{key} must be an integer, got {sec[key]!r}") from None
    if v < minimum:
        raise InputError(f"{where}.{key} must be >= {minimum}, got {v}")
    return v


def _opt_int(sec: Mapping[str, Any], key: str, default: int, minimum: int = 1) -> int:
    return _pos_int(sec, key, "fitness", minimum) if key in sec else default


def fitness_score(config: Mapping[str, Any]) -> str:
    """``fitness.score`` of a config (`autosynth.labels.fitness_score`), checked (target when absent)."""
    score = labels.fitness_score(config)
    if score not in SCORES:
        raise InputError(f"fitness.score must be one of {', '.join(SCORES)}, got {score!r}")
    return str(score)


def trial_threads(want: Any) -> int:
    """Torch threads a trial should use in this process for the config value ``threads``
    ``want`` (> 0: as given; 0: all cores of the process's CPU set, divided by
    ``$AUTOSYNTH_PARALLEL_TRIALS`` when an executor runs that many trials side by side, and 1
    inside a `multiprocessing` worker process unless that variable says otherwise)."""
    want = want or 0
    try:
        want = int(want)
    except (TypeError, ValueError):
        raise InputError(f"threads must be an integer (0 = automatic), got {want!r}") from None
    if want < 0:
        raise InputError(f"threads must be >= 0, got {want}")
    if want > 0:
        return want
    cores = available_cores()
    env = os.environ.get("AUTOSYNTH_PARALLEL_TRIALS", "")
    if env.strip():
        try:
            side_by_side = max(1, int(env))
        except ValueError:
            raise InputError(f"AUTOSYNTH_PARALLEL_TRIALS must be an integer, got {env!r}") from None
        return max(1, cores // side_by_side)
    if multiprocessing.parent_process() is not None:
        return 1
    return max(1, cores)


def lr_rate(schedule: str, lr: float, final: float, iterations: int) -> Callable[[int], float] | None:
    """The learning rate of step t (1-based) under ``schedule`` (see
    `autosynth.fitness.training.train_surrogate`); None for "constant" (the optimiser's own
    rate is left alone)."""
    if schedule not in LR_SCHEDULES:
        raise InputError(f"fitness.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {schedule!r}")
    if not 0.0 <= final <= 1.0:
        raise InputError(f"fitness.lr_final must be in [0, 1] (a fraction of fitness.lr), got {final}")
    if schedule == "constant":
        return None
    horizon = max(int(iterations), 1)
    return lambda t: lr * (final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * (t - 1) / horizon)))


def tail_points(t: int, tail: int, every: int) -> list[int]:
    """t and up to ``tail`` - 1 iterations every ``every`` before it, none in the first half
    of a t-iteration trial: the score points a ``fitness.tail`` mean ending at t averages."""
    return [t - j * every for j in range(tail) if 2 * (t - j * every) >= t]


def registration_options(fit: Mapping[str, Any]) -> dict[str, Any]:
    """``fitness.registration`` with its defaults, checked; `InputError` naming the key."""
    sec = fit.get("registration") or {}
    if not isinstance(sec, Mapping):
        raise InputError(f"fitness.registration must be a mapping of {', '.join(REGISTRATION_DEFAULTS)}, got {sec!r}")
    out = dict(REGISTRATION_DEFAULTS)
    for k, v in sec.items():
        if k not in out:
            raise InputError(f"fitness.registration: unknown key {k!r}; valid: {', '.join(sorted(out))}")
        out[k] = v
    if not isinstance(out["net"], str) or not out["net"]:
        raise InputError(f"fitness.registration.net must name a registration network (bpnet, idam), got {out['net']!r}")
    for key, low in (("views", 1), ("workers", 0)):
        v = out[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < low:
            raise InputError(f"fitness.registration.{key} must be an integer >= {low}, got {v!r}")
        out[key] = int(v)
    theta = out["max_error_deg"]
    if isinstance(theta, bool) or not isinstance(theta, (int, float)) or not 0.0 < float(theta) <= 180.0:
        raise InputError(f"fitness.registration.max_error_deg must be a number in (0, 180], got {theta!r}")
    out["max_error_deg"] = float(theta)
    return out


# ----------------------------------------------------------------------------- the fitness section
@dataclass(frozen=True)
class FitnessOptions:
    """The ``fitness`` section, checked (`read_fitness`); ``raw``: the section as given,
    for the trial's record and its checkpoint key."""

    raw: Mapping[str, Any]
    score: str
    num_shapes: int
    iterations: int
    crn: bool
    ema: float
    tail: int
    tail_every: int
    lr_schedule: str
    lr_final: float
    holdout: int
    repeats: int
    registration: Mapping[str, Any]  # `registration_options`: eq. 1's network, views and theta

    def tail_points(self, t: int) -> list[int]:
        """The iterations whose scores a t-iteration trial's fitness averages: t and up to
        tail - 1 more every tail_every before it, none in the first half of the trial (a
        short trial, e.g. a multi-fidelity rung, averages fewer)."""
        return tail_points(t, self.tail, self.tail_every)

    def score_plan(self, start: int, score_at: Sequence[int], known: Mapping[int, float],
                   resume) -> tuple[list[int], list[int]]:
        """(the iterations whose fitness is reported on the way, the iterations the target
        must be scored at) of a trial continuing from ``start`` with the scores ``known`` (a
        tail may reach back into the run it continues: `InputError` where a score it needs is
        missing; ``resume`` names the checkpoint in the message)."""
        wanted = sorted({int(t) for t in score_at if start < int(t) < self.iterations})
        needed = sorted({p for t in [*wanted, self.iterations] for p in self.tail_points(t)})
        missing = [p for p in needed if p <= start and p not in known]
        if missing:
            raise InputError(f"{resume}: fitness.tail needs target scores at iterations {missing}, before the "
                             f"checkpoint's iteration {start}, which it does not hold")
        return wanted, needed


def read_fitness(config: Mapping[str, Any]) -> FitnessOptions:
    """The ``fitness`` section of ``config`` as `FitnessOptions`, checked (what a search
    needs to know of any fitness function's budget and schedule)."""
    fit = _section(config, "fitness")
    crn = fit.get("crn", False)
    if not isinstance(crn, bool):
        raise InputError(f"fitness.crn must be true or false, got {crn!r}")
    try:
        ema = float(fit.get("ema", 0.0) or 0.0)
    except (TypeError, ValueError):
        raise InputError(f"fitness.ema must be a number in [0, 1), got {fit.get('ema')!r}") from None
    if not 0.0 <= ema < 1.0:
        raise InputError(f"fitness.ema must be in [0, 1) (0 = score the last weights), got {ema}")
    schedule = str(fit.get("lr_schedule", "constant") or "constant")
    try:
        final = float(fit.get("lr_final", 0.0) or 0.0)
    except (TypeError, ValueError):
        raise InputError(f"fitness.lr_final must be a number in [0, 1], got {fit.get('lr_final')!r}") from None
    lr_rate(schedule, 1.0, final, 1)  # checks both
    score = fitness_score(config)
    holdout = _opt_int(fit, "holdout", 0, 0)
    if score in ("relative", "holdout") and holdout < 1:
        raise InputError(f"fitness.score: {score} needs the Chamfer of held-out shapes: set fitness.holdout >= 1 "
                         "(e.g. 128)")
    return FitnessOptions(
        raw=dict(fit), score=score, num_shapes=_pos_int(fit, "num_shapes", "fitness"),
        iterations=_pos_int(fit, "iterations", "fitness"), crn=crn, ema=ema, tail=_opt_int(fit, "tail", 1),
        tail_every=_opt_int(fit, "tail_every", 100), lr_schedule=schedule, lr_final=final, holdout=holdout,
        repeats=_opt_int(fit, "repeats", 1), registration=registration_options(fit) if score == "registration" else {})


# ----------------------------------------------------------------------------- one trial's settings
@dataclass(frozen=True)
class SurrogateTraining:
    """What a surrogate trial trains with: the network's sizes and the optimiser's settings."""

    spec: Any  # nn.surrogate.SurrogateSpec
    batch_size: int
    lr: float
    log_every: int
    eval_batch: int
    train_eval: int  # D_syn shapes scored after training (0: none)


@dataclass(frozen=True)
class RegistrationTraining:
    """What an eq. 1 trial trains: the registration network and ``registration.train``'s step."""

    net: str
    net_config: Mapping[str, Any]
    pair_config: Any  # registration.pairs.make.PairConfig
    batch_size: int
    lr: float
    weight_decay: float


@dataclass(frozen=True)
class TrialSettings:
    """Everything a fitness trial reads of its config (`read_settings`)."""

    fitness: FitnessOptions
    sections: Mapping[str, Any]  # the config's synth, target, surrogate and top-level device, preset, threads, as given
    config_hash: str  # of the whole config (the trial's provenance)
    search_seed: int  # config seed: the streams' seed under fitness.crn
    device: str  # the config's device name (auto, cpu, cuda:N)
    threads: int  # torch threads of this trial in this process
    target_path: Any
    rotations: int
    target_points: int
    target_seed: int
    space: SearchSpace | None  # synth.space parsed, None: the built-in one
    union: str
    synth_workers: int
    surrogate: SurrogateTraining | None = None  # fitness.score other than registration
    registration: RegistrationTraining | None = field(default=None)  # fitness.score: registration

    def stream(self, seed: int) -> int:
        """The seed of a trial's random streams: common random numbers (``fitness.crn``) draw
        D_syn's shapes, the initial weights and the batch order of every trial of a search
        from the search's seed, not from the trial's own seed."""
        return self.search_seed if self.fitness.crn else int(seed)

    def for_repeat(self, search_seed: int) -> TrialSettings:
        """These settings for one training of a repeated trial: one repeat, the search seed given."""
        return replace(self, fitness=replace(self.fitness, repeats=1), search_seed=int(search_seed))


def _search_seed(config: Mapping[str, Any]) -> int:
    try:
        stream = int(config.get("seed", 0) or 0)
    except (TypeError, ValueError):
        raise InputError(f"seed must be an integer, got {config.get('seed')!r}") from None
    if stream < 0:
        raise InputError(f"seed must be >= 0, got {stream}")
    return stream


def _surrogate_training(config: Mapping[str, Any]) -> SurrogateTraining:
    from ..nn.surrogate import SurrogateSpec

    fit = config["fitness"]
    spec = SurrogateSpec.from_config(_section(config, "surrogate"))
    batch_size = _pos_int(fit, "batch_size", "fitness")
    log_every, eval_batch, train_eval = _opt_int(fit, "log_every", 25), _opt_int(fit, "eval_batch", 25), \
        _opt_int(fit, "train_eval_shapes", 0, 0)
    try:
        lr = float(fit["lr"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"fitness.lr must be a number, got {fit.get('lr')!r}") from None
    if not lr > 0:
        raise InputError(f"fitness.lr must be > 0, got {lr}")
    return SurrogateTraining(spec, batch_size, lr, log_every, eval_batch, train_eval)


def _registration_training(config: Mapping[str, Any], fit: FitnessOptions) -> RegistrationTraining:
    from ..registration.learned import models
    from ..registration.learned.train import train_config
    from ..registration.pairs.make import PairConfig

    if fit.ema > 0:
        raise InputError("fitness.ema averages the surrogate's weights; fitness.score: registration scores the "
                         "trained network itself: set fitness.ema: 0")
    if fit.lr_schedule != "constant":
        raise InputError("fitness.lr_schedule applies to the surrogate; fitness.score: registration trains with "
                         "registration.train's constant rate: set fitness.lr_schedule: constant")
    reg = _section(config, "registration")
    net = fit.registration["net"]
    ncfg = models.net_config(net, reg.get(net))  # InputError for an unknown network or key
    tcfg = train_config(reg.get("train"))
    return RegistrationTraining(net, ncfg, PairConfig.from_config(reg.get("pairs")), int(tcfg["batch_size"]),
                                float(tcfg["lr"]), float(tcfg["weight_decay"]))


def read_settings(config: Mapping[str, Any], target=None) -> TrialSettings:
    """The settings of a trial under ``config`` (target: a path, or None / "" for
    ``target.path``), checked; `InputError` saying which key is wrong."""
    syn, tgt = _section(config, "synth"), _section(config, "target")
    fit = read_fitness(config)
    eq1 = fit.score == "registration"
    surrogate = None if eq1 else _surrogate_training(config)
    registration = _registration_training(config, fit) if eq1 else None
    target_path = target or tgt.get("path")
    if not target_path:
        raise InputError("no target object given (pass one or set target.path)")
    sections = {k: config.get(k) for k in ("preset", "device", "threads")}
    sections.update(synth=dict(syn), target=dict(tgt), surrogate=dict(config.get("surrogate") or {}))
    return TrialSettings(
        fitness=fit, sections=sections, config_hash=config_hash(dict(config)), search_seed=_search_seed(config),
        device=config.get("device", "auto"), threads=trial_threads(config.get("threads", 0)),
        target_path=target_path, rotations=0 if eq1 else _pos_int(tgt, "rotations", "target"),
        target_points=0 if eq1 else _pos_int(tgt, "points", "target"), target_seed=int(tgt.get("seed", 0) or 0),
        space=load_space(syn.get("space")) if syn.get("space") else None, union=str(syn.get("union", "fast")),
        synth_workers=int(syn.get("workers", 1) or 1), surrogate=surrogate, registration=registration)


# ----------------------------------------------------------------------------- checkpoint keys
def _key_fitness(fit: FitnessOptions) -> dict[str, Any]:
    """The fitness keys a surrogate trial's checkpoint must match (see the module doc)."""
    decaying = fit.lr_schedule != "constant"
    out = {}
    for k, v in fit.raw.items():
        if k == "iterations" and decaying:  # every step's rate depends on the budget
            out[k] = v
        elif k in NOT_IN_KEY:
            continue
        elif k in ("lr_schedule", "lr_final") and not decaying:
            continue
        elif k == "tail_every" and fit.tail == 1:
            continue
        elif k in ELIDED_AT_DEFAULT and (v or ELIDED_AT_DEFAULT[k]) == ELIDED_AT_DEFAULT[k]:
            continue
        else:
            out[k] = v
    return out


def surrogate_checkpoint_key(policy, seed: int, s: TrialSettings) -> str:
    """What a surrogate trial's checkpoint must match to be continued: everything but
    fitness.iterations (with a decaying ``lr_schedule`` the iterations too)."""
    sections = {k: s.sections.get(k) for k in ("synth", "target", "surrogate", "device")}
    sections["arithmetic"] = ARITHMETIC
    fit = _key_fitness(s.fitness)
    if fit.get("crn"):  # the search's seed drives the trial's streams
        sections["seed"] = s.search_seed
    return f"{policy}|{int(seed)}|" + config_hash({**sections, "fitness": fit})


def registration_checkpoint_key(policy, seed: int, s: TrialSettings) -> str:
    """What a registration trial's checkpoint must match to be continued: everything that
    shapes its training and scoring, fitness.iterations excepted (a longer budget continues)."""
    r = s.registration
    fit = {k: v for k, v in s.fitness.raw.items() if k in REGISTRATION_FITNESS_KEYS}
    fit["registration"] = dict(s.fitness.registration)
    sections = {"synth": s.sections.get("synth"), "target": s.sections.get("target"), "device": s.sections.get("device"),
                "net_config": dict(r.net_config), "pairs": vars(r.pair_config),
                "train": {"batch_size": r.batch_size, "lr": r.lr, "weight_decay": r.weight_decay}}
    if s.fitness.crn:
        sections["seed"] = s.search_seed
    return f"registration|{policy}|{int(seed)}|" + config_hash({**sections, "fitness": fit})


def repeat_seeds(s: TrialSettings, seed: int) -> list[tuple[int, int]]:
    """(trial seed, search seed) of each of ``fitness.repeats`` trainings of a repeated trial:
    the first is the trial itself; repeat r > 0 draws its streams from
    ``seeding.derive_int(seed, "repeat", r)``, or under ``fitness.crn`` from the search seed
    derived the same way (so that crn repeats differ too)."""
    from .. import seeding

    base = s.search_seed
    out = [(int(seed), base)]
    for r in range(1, s.fitness.repeats):
        out.append((int(seed), seeding.derive_int(base, "repeat", r)) if s.fitness.crn
                   else (seeding.derive_int(seed, "repeat", r), base))
    return out
