"""One fitness trial: train on D_syn(P), score on the target (`run_trial`, the search's default
fitness function ``autosynth.fitness:run_trial``).

The surrogate's trial (``fitness.score`` target, relative or holdout) generates D_syn(P) with a
seed derived from the trial seed, trains a freshly initialised surrogate autoencoder on it with
Adam (batches drawn with another derived seed), and returns the mean symmetric Chamfer distance
of its reconstructions of the target dataset D_tgt, times 1e3 (the paper's tables; or its
ratio to held-out shapes', or the held-out shapes' alone). Lower is better. ``fitness.score:
registration`` is eq. 1 (`autosynth.fitness.registration`). Everything is a function of
(policy, target, config, seed): same seed, same device and same thread count give the same
fitness to the last bit.

The config is read once, by `autosynth.fitness.settings.read_settings`; what follows takes
its fields. Threads: ``config["threads"]`` > 0 is used as given; 0 means automatic (see
`autosynth.fitness.settings.trial_threads`).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import seeding
from ..device import peak_rss_mb, pick_device, torch_settings
from ..errors import InputError
from ..io import provenance
from ..nn.surrogate import SurrogateAE, count_parameters, init_parameters
from ..policy import Policy, as_policy
from ..synth import generate_points
from ..target import make_target
from .checkpoints import load_checkpoint, save_checkpoint
from .scoring import Scorer
from .settings import TrialSettings, read_settings, repeat_seeds, surrogate_checkpoint_key
from .training import SCALE, Progress, evaluate_chamfer, train_surrogate


def run_trial(policy, target, config: Mapping[str, Any], seed: int,
              progress: Progress | None = None, *, score_at: Sequence[int] = (),
              checkpoint=None, resume=None) -> dict[str, Any]:
    """Fitness of ``policy`` on ``target``: train the surrogate on D_syn(policy), score on D_tgt.

    Args:
        policy: a `autosynth.policy.Policy`, a ``{op: label}`` dict or a label string.
        target: path of the target object (``data:`` paths allowed); None or "" uses
            ``config["target"]["path"]``.
        config: a loaded preset (sections ``synth``, ``target``, ``surrogate``, ``fitness``;
            top-level ``device`` and ``threads``).
        seed: trial seed (>= 0); D_syn, initialisation and batches use seeds derived from it,
            or, with ``fitness.crn: true`` (common random numbers), from the search's
            ``config["seed"]``: then every trial of a search shares them, and the trial
            seed changes nothing (a re-evaluation repeats the same value).
        progress: optional callback ``(phase, done, total, info)``.
        score_at: iterations (< fitness.iterations) at which D_tgt is also scored on the
            way; ``fitness_at`` maps each of them and the last iteration to its fitness.
            The fitness at t read from a longer run equals a t-iteration trial's fitness
            to the last bit (constant learning rate, batch of iteration t fixed by the
            seed): one long run gives the whole learning curve of the fitness. Not so
            with ``fitness.lr_schedule: cosine``, whose rates depend on the budget.
        checkpoint: optional path; the training state after the last iteration (weights,
            Adam state, D_syn) is written there.
        resume: optional path of a checkpoint of the same (policy, seed, config) at fewer
            iterations; training continues from it instead of starting over, and the
            fitness equals that of an uninterrupted trial. ``seconds`` then counts only
            the continuation, and ``resumed_from`` gives the checkpoint's iteration.
            ``seconds_at`` gives, for each key of ``fitness_at``, the seconds a trial
            stopping there would have taken (scoring on the way excluded).

    Returns:
        A JSON-ready dict: ``fitness`` (mean Chamfer on D_tgt x1e3), ``fitness_std``,
        ``policy`` ({op: label}), ``labels``, ``seed``, ``seconds``, ``curve``,
        ``train_fitness`` (Chamfer x1e3 on D_syn shapes), ``peak_rss_mb``, ``iters_per_s``,
        ``timings``, ``device``, ``threads``, ``num_params``, ``target``, ``config`` (the
        sections used) and ``provenance``; ``fitness_last_at`` (the last weights' scores:
        ``fitness_at`` unless ``fitness.ema`` > 0), ``crn`` and ``stream_seed`` (the seed
        D_syn, initialisation and batches were drawn from).

    ``fitness.ema`` > 0 scores an exponential moving average of the weights (decay
    ``ema``, see `train_surrogate`) instead of the last weights. ``fitness.tail`` = n > 1
    makes the fitness the mean of n D_tgt scores, at the last iteration and at every
    ``fitness.tail_every`` iterations before it, none in the first half of the trial
    (fewer in a short trial); the scoring adds up to n - 1 evaluations of D_tgt, and
    ``fitness_at[t]`` is that mean ending at t, a t-iteration trial's fitness.
    ``fitness.holdout`` = n > 0 also draws n shapes of the policy that training never sees
    (their own seed stream: the training is that of a trial without them) and reports the
    scored model's Chamfer on them beside D_tgt's at every reported iteration
    (``target_at``, ``holdout_at``); ``fitness.score: relative`` makes every score (and so
    the fitness, ``fitness_at`` and ``fitness_last_at``) the ratio D_tgt / held-out instead
    of D_tgt's Chamfer (``fitness_score`` in the result says which; ``fitness_target`` is
    always the fitness a ``score: target`` trial would report, the tail mean of D_tgt's Chamfer).
    ``fitness.repeats`` = n > 1 trains n times independently and returns the mean (see
    `_repeated_trial`; ``repeats`` in the result; not with ``checkpoint`` / ``resume``).
    """
    t_start = time.perf_counter()
    pol = as_policy(policy)  # the one parse: a search passes {op: label}, the CLI a Policy
    seed = int(seed)
    if seed < 0:
        raise InputError(f"trial seed must be >= 0, got {seed}")
    s = read_settings(config, target)  # the one read of the config
    if s.fitness.repeats > 1:
        if checkpoint is not None or resume is not None:
            raise InputError("fitness.repeats > 1 averages independent trainings, which cannot be checkpointed or "
                             "resumed (search.rungs needs fitness.repeats: 1)")
        return _repeated_trial(pol, s, seed, progress, score_at, t_start)
    return _one_trial(pol, s, seed, progress, score_at, checkpoint, resume, t_start)


def _one_trial(pol: Policy, s: TrialSettings, seed: int, progress: Progress | None, score_at: Sequence[int],
               checkpoint, resume, t_start: float) -> dict[str, Any]:
    """One training of a trial, of the surrogate or of eq. 1's network."""
    if s.registration is not None:
        from .registration import run_registration_trial  # lazy: loads the registration networks

        return run_registration_trial(pol, s, seed, progress, score_at=score_at, checkpoint=checkpoint,
                                      resume=resume, t_start=t_start)
    device = pick_device(s.device)
    with torch_settings(device, s.threads):
        run = _train_and_score(pol, s, seed, device, t_start, progress, score_at, checkpoint, resume)
    return _trial_record(pol, s, seed, device, t_start, run)


def check_config(config: Mapping[str, Any]) -> TrialSettings:
    """Refuse (`InputError`) fitness settings no trial could run, before a search starts its
    first trial: otherwise each trial would fail alone and the search end without a policy.
    Returns the settings (the target left to the search, which checks its file itself)."""
    return read_settings(config, "(the search's target)")


def _repeated_trial(pol: Policy, s: TrialSettings, seed: int, progress: Progress | None, score_at: Sequence[int],
                    t_start: float) -> dict[str, Any]:
    """`run_trial` with ``fitness.repeats`` = n > 1: n independent trainings (own D_syn,
    initial weights and batches; `autosynth.fitness.settings.repeat_seeds`), each scored as a
    one-repeat trial; the fitness and every ``fitness_at`` / ``fitness_last_at`` value is
    their mean, the first training's record carries the rest (curve, train_fitness, ...),
    ``repeats`` lists each training's seed, fitness and seconds, and ``seconds`` /
    ``seconds_at`` add up."""
    recs = [_one_trial(pol, s.for_repeat(search_seed), trial_seed, progress, score_at, None, None,
                       time.perf_counter())
            for trial_seed, search_seed in repeat_seeds(s, seed)]
    out = dict(recs[0])

    def mean(key: str) -> dict[str, float]:
        return {t: float(np.mean([r[key][t] for r in recs])) for t in recs[0][key]}

    targets = [r.get("fitness_target") for r in recs]
    helds = [r.get("fitness_holdout") for r in recs]
    out.update(fitness=float(np.mean([r["fitness"] for r in recs])), fitness_at=mean("fitness_at"),
               fitness_target=None if None in targets else float(np.mean(targets)),
               fitness_holdout=None if None in helds else float(np.mean(helds)),
               fitness_last_at=mean("fitness_last_at"),
               **({k: mean(k) for k in ("target_at", "holdout_at") if k in recs[0]}),
               seconds_at={t: float(sum(r["seconds_at"][t] for r in recs)) for t in recs[0]["seconds_at"]},
               train_fitness=float(np.mean([r["train_fitness"] for r in recs])) if recs[0].get("train_fitness")
               is not None else None,
               seed=seed, seconds=time.perf_counter() - t_start,
               repeats=[{"seed": r["seed"], "stream_seed": r["stream_seed"], "fitness": r["fitness"],
                         "seconds": r["seconds"]} for r in recs])
    out["config"] = {**out["config"], "fitness": dict(s.fitness.raw)}
    out["provenance"] = provenance(kind="fitness_trial", policy=pol.to_dict(), seed=seed,
                                   config_hash=s.config_hash, repeats=s.fitness.repeats,
                                   torch=recs[0]["provenance"].get("torch"))
    return out


# ----------------------------------------------------------------------------- the surrogate's trial
def _initial_state(pol: Policy, s: TrialSettings, stream: int, ck: Mapping[str, Any] | None,
                   progress: Progress | None) -> tuple[Any, np.ndarray, float]:
    """(model, D_syn, seconds generating it): fresh (D_syn generated, weights seeded) or
    those of the checkpoint ``ck`` a trial continues."""
    model = SurrogateAE(s.surrogate.spec)
    if ck is not None:
        d_syn = np.asarray(ck["d_syn"])
        model.load_state_dict(ck["model"])
        return model, d_syn, 0.0
    n = s.fitness.num_shapes
    if progress:
        progress("generate", 0, n, {})
    t0 = time.perf_counter()
    d_syn = generate_points(pol, n, s.surrogate.spec.points, seeding.derive_int(stream, "fitness", "dsyn"),
                            workers=s.synth_workers, space=s.space, union=s.union)
    t_gen = time.perf_counter() - t0
    if progress:
        progress("generate", n, n, {})
    init_parameters(model, seeding.torch_generator(stream, "fitness", "init"))
    return model, d_syn, t_gen


def _holdout_set(pol: Policy, s: TrialSettings, stream: int) -> np.ndarray | None:
    """``fitness.holdout`` shapes of the policy that training never sees (None for 0), drawn
    from their own stream (``derive_int(stream, "fitness", "holdout")``), so D_syn, the
    weights and the training are those of a trial without them, to the last bit."""
    if not s.fitness.holdout:
        return None
    return generate_points(pol, s.fitness.holdout, s.surrogate.spec.points,
                           seeding.derive_int(stream, "fitness", "holdout"), workers=s.synth_workers, space=s.space,
                           union=s.union)


def _initial_average(model, ema: float, ck: Mapping[str, Any] | None, resume, device: str):
    """The weight average a trial starts from (``fitness.ema`` > 0; else None): the initial
    weights, or the average stored in the checkpoint it continues."""
    if not ema > 0:
        return None
    averaged = copy.deepcopy(model)
    if ck is not None:
        if ck.get("ema") is None:
            raise InputError(f"{resume}: checkpoint holds no weight average (fitness.ema)")
        averaged.load_state_dict(ck["ema"])
    averaged.to(device)
    return averaged


@dataclass
class _TrialRun:
    """What training and scoring one trial produced (`_train_and_score`)."""

    start: int  # the iteration it continued from (0: from scratch)
    stream: int  # the seed D_syn, initialisation and batches were drawn from
    wanted: list[int]  # iterations (< fitness.iterations) whose fitness is reported too
    scorer: Scorer
    train: dict[str, Any]  # `train_surrogate`'s result
    per_rot: np.ndarray  # the final D_tgt scores, one per rotation (x1e3)
    train_fit: float | None
    timings: dict[str, float]
    peak_cuda: float | None
    num_params: int


def _train_and_score(pol: Policy, s: TrialSettings, seed: int, device: str, t_start: float,
                     progress: Progress | None, score_at: Sequence[int], checkpoint, resume) -> _TrialRun:
    """`run_trial`'s work under its torch settings: target, D_syn, training, scores."""
    import torch

    fit, sur = s.fitness, s.surrogate
    stream, iterations = s.stream(seed), fit.iterations
    # the target first: a bad target file fails before any long work
    t0 = time.perf_counter()
    d_tgt = make_target(s.target_path, s.rotations, s.target_points, s.target_seed)
    t_target = time.perf_counter() - t0
    key = surrogate_checkpoint_key(pol, seed, s)
    ck = load_checkpoint(resume, key) if resume else None
    start = int(ck["iteration"]) if ck else 0
    if start > iterations:
        raise InputError(f"{resume}: checkpoint at iteration {start}, beyond fitness.iterations={iterations}")
    model, d_syn, t_gen = _initial_state(pol, s, stream, ck, progress)
    t0 = time.perf_counter()
    holdout = _holdout_set(pol, s, stream)
    t_gen += time.perf_counter() - t0
    averaged = _initial_average(model, fit.ema, ck, resume, device)
    model.to(device)
    scores = {int(k): float(v) for k, v in ((ck or {}).get("scores") or {}).items()}
    wanted, needed = fit.score_plan(start, score_at, scores, resume)
    scorer = Scorer(d_tgt, fit, sur.eval_batch, device, averaged, scores, set(wanted), t_start, holdout)
    tr = train_surrogate(model, d_syn, iterations=iterations, batch_size=sur.batch_size, lr=sur.lr,
                         seed=seeding.derive_int(stream, "fitness", "train"), device=device,
                         log_every=sur.log_every, progress=progress,
                         score_at=[p for p in needed if start < p < iterations], on_score=scorer,
                         start_iteration=start, optimizer_state=ck["optimizer"] if ck else None,
                         keep_optimizer=checkpoint is not None, averaged=averaged, ema=fit.ema,
                         lr_schedule=fit.lr_schedule, lr_final=fit.lr_final)
    t0 = time.perf_counter()
    per_rot = scorer.score_point(iterations, model, final=True)
    if checkpoint is not None:
        save_checkpoint(checkpoint, key=key, iteration=iterations, model=model,
                        optimizer_state=tr.get("optimizer_state"), d_syn=d_syn,
                        ema=averaged.state_dict() if averaged is not None else None,
                        scores={str(k): v for k, v in sorted(scorer.scores.items())} if fit.tail > 1 else None)
    scored = averaged if averaged is not None else model
    train_fit = (float(evaluate_chamfer(scored, d_syn[:sur.train_eval], sur.eval_batch, device).mean() * SCALE)
                 if sur.train_eval else None)
    t_eval = time.perf_counter() - t0
    if progress:  # the fitness (tail mean), not only the last score
        progress("evaluate", len(d_tgt), len(d_tgt), {"fitness": scorer.fitness(iterations)})
    peak_cuda = (torch.cuda.max_memory_allocated(device) / 1e6) if device.startswith("cuda") else None
    timings = {"target_s": t_target, "generate_s": t_gen, "train_s": tr["seconds"], "evaluate_s": t_eval}
    return _TrialRun(start, stream, wanted, scorer, tr, per_rot, train_fit, timings, peak_cuda, count_parameters(model))


def _trial_record(pol: Policy, s: TrialSettings, seed: int, device: str, t_start: float,
                  run: _TrialRun) -> dict[str, Any]:
    """`run_trial`'s JSON-ready result (see there)."""
    import torch

    fit, it = s.fitness, s.fitness.iterations
    used = {k: s.sections.get(k) for k in ("preset", "device", "threads")}
    used.update({"synth": dict(s.sections["synth"]), "target": dict(s.sections["target"]),
                 "surrogate": s.surrogate.spec.to_dict(), "fitness": dict(fit.raw)})
    fitness_at = {str(t): run.scorer.fitness(t) for t in [*run.wanted, it]}
    fitness = fitness_at[str(it)]
    if not math.isfinite(fitness):
        raise FloatingPointError("the fitness is not finite (training diverged)")
    seconds_at = run.scorer.seconds_at
    seconds_at[str(it)] = time.perf_counter() - t_start - run.scorer.scoring
    return {
        "fitness": fitness,
        "fitness_at": fitness_at,
        "fitness_last_at": run.scorer.last_at,
        "fitness_score": fit.score,
        "fitness_target": run.scorer.fitness_target(it),
        "fitness_holdout": run.scorer.fitness_holdout(it),
        **({"target_at": run.scorer.target_at, "holdout_at": run.scorer.holdout_at} if fit.holdout else {}),
        "seconds_at": seconds_at,
        "crn": fit.crn,
        "stream_seed": run.stream,
        "resumed_from": run.start,
        "fitness_std": float(run.per_rot.std()),
        "policy": pol.to_dict(),
        "labels": str(pol),
        "seed": seed,
        "seconds": time.perf_counter() - t_start,
        "curve": run.train["curve"],
        "train_fitness": run.train_fit,
        "peak_rss_mb": peak_rss_mb(),
        "peak_cuda_mb": run.peak_cuda,
        "iters_per_s": run.train["iters_per_s"],
        "timings": run.timings,
        "device": device,
        "threads": s.threads,
        "num_params": run.num_params,
        "target": {"path": str(s.target_path), "rotations": s.rotations, "points": s.target_points,
                   "seed": s.target_seed},
        "config": used,
        "provenance": provenance(kind="fitness_trial", policy=pol.to_dict(), seed=seed,
                                 config_hash=s.config_hash, torch=torch.__version__),
    }
