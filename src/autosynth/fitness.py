"""The fitness of a policy: train the surrogate on D_syn(P), score it on D_tgt.

One trial (`run_trial`) generates D_syn(P) with a seed derived from the trial seed,
trains a freshly initialised surrogate autoencoder on it with Adam (batches drawn with
another derived seed), and returns the mean symmetric Chamfer distance of its
reconstructions of the target dataset D_tgt, times 1e3 (the paper's tables). Lower is
better. Everything is a function of (policy, target, config, seed): same seed, same
device and same thread count give the same fitness to the last bit.

Threads: ``config["threads"]`` > 0 is used as given; 0 means automatic: all cores of the
process's CPU set, divided by ``$AUTOSYNTH_PARALLEL_TRIALS`` when an executor runs that
many trials side by side, and 1 inside a `multiprocessing` worker process unless that
variable says otherwise.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import seeding
from .checkpoint_io import write_checkpoint
from .config import config_hash
from .device import peak_rss_mb, pick_device  # peak_rss_mb: also this module's API
from .errors import InputError
from .io import provenance
from .nn.averaging import WeightAverage
from .nn.chamfer import chamfer
from .nn.flat_adam import FlatAdam
from .nn.surrogate import SurrogateAE, SurrogateSpec, count_parameters, init_parameters
from .paths import resolve_data_path
from .policy import Policy, SearchSpace, as_policy
from .synth import generate_points
from .target import make_target
from .trial_settings import (  # noqa: F401 - CHECKPOINT_FORMAT, LR_SCHEDULES, load_checkpoint, tail_points: this module's API too
    CHECKPOINT_FORMAT,
    LR_SCHEDULES,
    _fitness_options,
    _legacy_array_globals,
    _pos_int,
    _schedule_options,
    _section,
    _stream_seed,
    _torch_settings,
    load_checkpoint,
    lr_rate,
    tail_points,
    trial_threads,
)

#: progress callback: (phase, done, total, info) with phase in generate/train/evaluate
Progress = Callable[[str, int, int, dict], None]

SCALE = 1e3  # Chamfer is reported x 10^3

# ----------------------------------------------------------------------------- training
class _Batches:
    """The batch stream of `train_surrogate`: ``bs`` indices at a time, epoch by epoch from
    permutations of ``range(n)`` drawn from ``seeding.rng(seed, "batches")`` (without
    replacement within an epoch)."""

    def __init__(self, n: int, bs: int, seed: int):
        self.n, self.bs = n, bs
        self.rng = seeding.rng(seed, "batches")
        self.order = np.empty(0, dtype=np.int64)

    def _fill(self) -> None:
        while len(self.order) < self.bs:
            self.order = np.concatenate([self.order, self.rng.permutation(self.n)])

    def skip(self, count: int) -> None:
        """Replay the batches of ``count`` iterations already done (index draws only)."""
        for _ in range(count):
            self._fill()
            self.order = self.order[self.bs:]

    def take(self) -> np.ndarray:
        """The next batch's indices."""
        self._fill()
        take, self.order = self.order[:self.bs], self.order[self.bs:]
        return take


def _training_data(data: np.ndarray) -> np.ndarray:
    """``data`` as an array, checked: (N, P, 3) with N > 0, finite."""
    data = np.asarray(data)
    if data.ndim != 3 or data.shape[2] != 3 or len(data) == 0:
        raise InputError(f"training data must be (N, P, 3) with N > 0, got shape {data.shape}")
    if not np.isfinite(data).all():
        raise InputError("training data holds NaN or infinite coordinates")
    return data


def train_surrogate(model, data: np.ndarray, *, iterations: int, batch_size: int, lr: float, seed: int,
                    device: str = "cpu", log_every: int = 25, progress: Progress | None = None,
                    score_at: Sequence[int] = (), on_score: Callable[[int, Any], None] | None = None,
                    start_iteration: int = 0, optimizer_state: Mapping[str, Any] | None = None,
                    keep_optimizer: bool = False, averaged=None, ema: float = 0.0,
                    lr_schedule: str = "constant", lr_final: float = 0.0) -> dict[str, Any]:
    """Train ``model`` in place on ``data`` (N, P, 3) float32 with Adam and Chamfer loss.

    Batches are drawn epoch by epoch from a permutation stream ``seeding.rng(seed,
    "batches")`` (without replacement within an epoch). Returns ``curve`` (list of
    ``{"iteration", "train_chamfer"}``, the mean batch loss x1e3 over each window of
    ``log_every`` iterations), ``seconds``, ``iters_per_s`` and ``final_loss`` (x1e3).

    The batch of iteration t depends only on ``seed`` and t. With ``lr_schedule``
    "constant" the learning rate is ``lr`` throughout, so iteration t of a long run is the
    same computation as the last iteration of a t-iteration run. With "cosine" step t
    (1-based) uses ``lr * (f + (1 - f) * (1 + cos(pi * (t - 1) / iterations)) / 2)``,
    f = ``lr_final``: a function of t and ``iterations``, so a run can still be continued
    (``start_iteration``), but only towards the same ``iterations``.
    ``on_score(t, model)`` is called after iteration t for every t in ``score_at`` (the model is put back into training mode afterwards; scoring in eval
    mode under ``no_grad`` changes neither the weights nor the BatchNorm statistics).

    Continuation: ``start_iteration`` > 0 with the ``optimizer_state`` saved after that
    many iterations (``keep_optimizer=True`` returns it as ``optimizer_state``) and the
    model holding the weights of then continues the run to ``iterations``: the batch
    stream is replayed up to ``start_iteration`` without computing anything, so the
    continued run is the same computation as one uninterrupted run.

    Weight averaging: ``averaged`` (a module of the same architecture) with ``ema`` in
    (0, 1) is updated after every step t to the exponential moving average of the
    weights and BatchNorm statistics, with decay ``min(ema, 1 - 1/t)`` (a plain running
    mean until the horizon 1/(1-ema) is reached, so the initial weights do not linger).
    It must hold the average of iteration ``start_iteration`` (the model's weights when
    starting from 0). The average of iteration t is a function of the seed and t only.
    """
    import torch

    data = _training_data(data)
    x_all = torch.from_numpy(np.array(data, dtype=np.float32)).to(device)
    # torch's Adam (foreach) on one flat tensor holding every parameter: bitwise its update,
    # ten ops per step instead of ten per parameter tensor (`autosynth.nn.flat_adam`)
    opt = FlatAdam(model.parameters(), lr=float(lr))
    start = int(start_iteration)
    if start < 0 or start > int(iterations):
        raise InputError(f"start_iteration must be in [0, iterations={iterations}], got {start}")
    if start and optimizer_state is None:
        raise InputError("continuing a run (start_iteration > 0) needs its optimizer_state")
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    batches = _Batches(len(data), int(batch_size), seed)
    batches.skip(start)
    rate = lr_rate(lr_schedule, float(lr), float(lr_final), int(iterations))
    decay = float(ema)
    if averaged is not None and not 0.0 < decay < 1.0:
        raise InputError(f"fitness.ema must be in (0, 1) when averaging weights, got {ema}")
    average = WeightAverage(model, averaged, decay) if averaged is not None else None
    model.train()
    t0 = time.perf_counter()
    curve = _train_steps(model, opt, x_all, batches, range(start + 1, int(iterations) + 1), iterations,
                         device=device, average=average, log_every=log_every, progress=progress,
                         scores={int(t) for t in score_at}, on_score=on_score, rate=rate)
    seconds = time.perf_counter() - t0
    done = int(iterations) - start
    out = {
        "curve": curve,
        "seconds": seconds,
        "iters_per_s": done / seconds if seconds > 0 else float("inf"),
        "final_loss": curve[-1]["train_chamfer"] if curve else float("nan"),
    }
    if keep_optimizer:
        out["optimizer_state"] = opt.state_dict()
    return out


def _train_steps(model, opt, x_all, batches: _Batches, steps: range, iterations: int, *, device: str,
                 average: WeightAverage | None, log_every: int, progress: Progress | None, scores: set[int],
                 on_score: Callable[[int, Any], None] | None,
                 rate: Callable[[int], float] | None = None) -> list[dict[str, float]]:
    """The iterations ``steps`` of `train_surrogate`; returns the loss curve (x1e3 per window)."""
    import torch

    curve: list[dict[str, float]] = []
    window: list[float] = []
    graphs = _input_graphs(model, x_all)
    for it in steps:
        if rate is not None:
            for group in opt.param_groups:
                group["lr"] = rate(it)
        sel = torch.from_numpy(batches.take()).to(device)
        batch = x_all[sel]
        loss = chamfer(model(batch) if graphs is None else model(batch, graphs[sel]), batch).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if average is not None:
            average.update(it)
        window.append(float(loss.detach()))
        if it % log_every == 0 or it == iterations:
            value = float(np.mean(window)) * SCALE
            curve.append({"iteration": it, "train_chamfer": value})
            window = []
            if not math.isfinite(value):
                raise FloatingPointError(f"training diverged at iteration {it} (loss {value})")
            if progress:
                progress("train", it, int(iterations), {"train_chamfer": value})
        if on_score is not None and it in scores:
            on_score(it, model)
            model.train()
    return curve


#: most neighbour indices `_input_graphs` keeps (256 MB of int64); the paper preset's D_syn
#: (1024 clouds x 1024 points x k 20) is 21M
GRAPH_CACHE_ELEMS = 1 << 25


def _input_graphs(model, x_all):
    """The first kNN graph of every training cloud, computed once for a run of steps
    (`SurrogateAE.input_graphs`), or None: a model without it, or where the model declines
    (see there), or more than ``GRAPH_CACHE_ELEMS`` indices. Each batch then reads its rows
    instead of searching again: the same indices, so the same training to the last bit."""
    make = getattr(model, "input_graphs", None)
    spec = getattr(model, "spec", None)
    if make is None or spec is None or x_all.shape[0] * x_all.shape[1] * int(spec.k) > GRAPH_CACHE_ELEMS:
        return None
    return make(x_all)


def evaluate_chamfer(model, data: np.ndarray, batch_size: int = 25, device: str = "cpu") -> np.ndarray:
    """Per-cloud Chamfer (not scaled) of the model's reconstructions of ``data`` (R, P, 3) -> (R,)."""
    import torch

    model.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(data), int(batch_size)):
            x = torch.from_numpy(np.array(data[s:s + int(batch_size)], dtype=np.float32)).to(device)
            out.append(chamfer(model(x), x).double().cpu().numpy())
    return np.concatenate(out)


# ----------------------------------------------------------------------------- checkpoints
def fit_tail(config: Mapping[str, Any]) -> int:
    try:
        return int(dict(config.get("fitness") or {}).get("tail", 1))
    except (TypeError, ValueError):
        return 0


#: the surrogate training's arithmetic: raised when a change of kernels changes its roundings
#: (2: the fused EdgeConv / batch-norm passes of 2026-12-24), so that a checkpoint written
#: under another one is trained again instead of continued with different sums
ARITHMETIC = 2


def _checkpoint_key(pol: Policy, seed: int, config: Mapping[str, Any]) -> str:
    """What a checkpoint must match to be continued: everything but fitness.iterations
    (with a decaying ``lr_schedule`` the iterations too: the rate of every step depends on them)."""
    # crn / ema / a constant schedule / no holdout / the target score at their defaults are left out: checkpoints
    # of earlier versions still match
    raw = dict(config.get("fitness") or {})
    decaying = (raw.get("lr_schedule") or "constant") != "constant"
    fit = {k: v for k, v in raw.items()
           if (k != "iterations" or decaying) and not (k in ("crn", "ema") and not v)
           and not (k == "lr_schedule" and not decaying) and not (k == "lr_final" and not decaying)
           and not (k == "repeats" and v == 1) and not (k == "holdout" and not v)
           and not (k == "score" and (v or "target") == "target") and k != "registration"
           and not (k == "tail" and v == 1) and not (k == "tail_every" and fit_tail(config) == 1)}
    sections = {k: config.get(k) for k in ("synth", "target", "surrogate", "device")}
    sections["arithmetic"] = ARITHMETIC
    if fit.get("crn"):  # the search's seed drives the trial's streams
        sections["seed"] = int(config.get("seed", 0) or 0)
    return f"{pol}|{int(seed)}|" + config_hash({**sections, "fitness": fit})


def save_checkpoint(path, *, key: str, iteration: int, model, optimizer_state, d_syn: np.ndarray,
                    ema: Mapping[str, Any] | None = None, scores: Mapping[str, float] | None = None) -> None:
    """Write a trial's training state (atomically, through `autosynth.checkpoint_io`);
    ``ema``: the state of the weight average (fitness.ema > 0), else not stored."""
    import torch

    state = {"format": CHECKPOINT_FORMAT, "key": key, "iteration": int(iteration),
             "model": model.state_dict(), "optimizer": optimizer_state,
             "d_syn": torch.from_numpy(np.ascontiguousarray(d_syn))}  # a tensor: loadable with weights_only
    if ema is not None:
        state["ema"] = ema
    if scores is not None:  # fitness.tail: D_tgt scores so far, {iteration: score}
        state["scores"] = dict(scores)
    write_checkpoint(path, state)


# ----------------------------------------------------------------------------- one trial
@dataclass(frozen=True)
class TrialConfig:
    """The validated settings of one trial, read from a preset by `trial_config`."""

    synth: Mapping[str, Any]
    target: Mapping[str, Any]
    fitness: Mapping[str, Any]
    spec: SurrogateSpec
    num_shapes: int
    iterations: int
    batch_size: int
    log_every: int
    eval_batch: int
    train_eval: int
    crn: bool
    ema: float
    tail: int
    tail_every: int
    lr_schedule: str
    lr_final: float
    stream: int  # the seed D_syn, initialisation and batches are drawn from
    lr: float
    target_path: Any
    rotations: int
    target_points: int
    target_seed: int
    space: SearchSpace | None
    holdout: int = 0  # fitness.holdout: shapes of the policy held out of training, scored beside D_tgt
    score: str = "target"  # fitness.score: target | relative (D_tgt's Chamfer over the held-out shapes')

    def tail_points(self, t: int) -> list[int]:
        """The iterations whose scores a t-iteration trial's fitness averages: t and up to
        tail - 1 more every tail_every before it, none in the first half of the trial (a
        short trial, e.g. a multi-fidelity rung, averages fewer)."""
        return tail_points(t, self.tail, self.tail_every)


#: fitness.score: target (the paper's surrogate value, D_tgt's Chamfer x1e3), relative (D_tgt's Chamfer over the
#: held-out shapes'), holdout (the held-out shapes' Chamfer alone: a control that never sees the target, for
#: measuring what the others are worth; never a preset's default), registration (eq. 1 of the paper: the
#: registration network trained on D_syn(P), scored on views of the target; `autosynth.fitness_registration`)
SCORES = ("target", "relative", "holdout", "registration")


def fitness_score(config: Mapping[str, Any]) -> str:
    """``fitness.score`` of a config, checked (target when absent)."""
    score = (config.get("fitness") or {}).get("score", "target") or "target"
    if score not in SCORES:
        raise InputError(f"fitness.score must be one of {', '.join(SCORES)}, got {score!r}")
    return str(score)


def _score_options(fit: Mapping[str, Any]) -> tuple[int, str]:
    """(holdout, score) of a fitness section, checked (defaults: 0, target)."""
    holdout = _pos_int(fit, "holdout", "fitness", 0) if "holdout" in fit else 0
    score = fitness_score({"fitness": fit})
    if score in ("relative", "holdout") and holdout < 1:
        raise InputError(f"fitness.score: {score} needs the Chamfer of held-out shapes: set fitness.holdout >= 1 "
                         "(e.g. 128)")
    return holdout, score


def trial_config(config: Mapping[str, Any], seed: int, target=None) -> TrialConfig:
    """The settings of a trial with ``seed`` under ``config`` (target: as in `run_trial`),
    checked; `InputError` saying which key is wrong."""
    syn = _section(config, "synth")
    tgt = _section(config, "target")
    fit = _section(config, "fitness")
    spec = SurrogateSpec.from_config(_section(config, "surrogate"))
    num_shapes = _pos_int(fit, "num_shapes", "fitness")
    iterations = _pos_int(fit, "iterations", "fitness")
    batch_size = _pos_int(fit, "batch_size", "fitness")
    log_every = _pos_int(fit, "log_every", "fitness") if "log_every" in fit else 25
    eval_batch = _pos_int(fit, "eval_batch", "fitness") if "eval_batch" in fit else 25
    train_eval = _pos_int(fit, "train_eval_shapes", "fitness", 0) if "train_eval_shapes" in fit else 0
    crn, ema, tail, tail_every = _fitness_options(fit)
    lr_schedule, lr_final = _schedule_options(fit)
    holdout, score = _score_options(fit)
    stream = _stream_seed(config, seed, crn)
    try:
        lr = float(fit["lr"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"fitness.lr must be a number, got {fit.get('lr')!r}") from None
    if not lr > 0:
        raise InputError(f"fitness.lr must be > 0, got {lr}")
    target_path = target or tgt.get("path")
    if not target_path:
        raise InputError("no target object given (pass one or set target.path)")
    rotations = _pos_int(tgt, "rotations", "target")
    tpoints = _pos_int(tgt, "points", "target")
    tseed = int(tgt.get("seed", 0) or 0)
    space = SearchSpace.from_yaml(resolve_data_path(syn["space"])) if syn.get("space") else None
    return TrialConfig(syn, tgt, fit, spec, num_shapes, iterations, batch_size, log_every, eval_batch, train_eval,
                       crn, ema, tail, tail_every, lr_schedule, lr_final, stream, lr, target_path, rotations, tpoints, tseed, space,
                       holdout, score)


def _initial_state(pol: Policy, tc: TrialConfig, ck: Mapping[str, Any] | None,
                   progress: Progress | None) -> tuple[Any, np.ndarray, float]:
    """(model, D_syn, seconds generating it): fresh (D_syn generated, weights seeded) or
    those of the checkpoint ``ck`` a trial continues."""
    model = SurrogateAE(tc.spec)
    if ck is not None:
        d_syn = np.asarray(ck["d_syn"])
        model.load_state_dict(ck["model"])
        return model, d_syn, 0.0
    if progress:
        progress("generate", 0, tc.num_shapes, {})
    t0 = time.perf_counter()
    d_syn = generate_points(pol, tc.num_shapes, tc.spec.points, seeding.derive_int(tc.stream, "fitness", "dsyn"),
                            workers=int(tc.synth.get("workers", 1) or 1), space=tc.space,
                            union=str(tc.synth.get("union", "fast")))
    t_gen = time.perf_counter() - t0
    if progress:
        progress("generate", tc.num_shapes, tc.num_shapes, {})
    init_parameters(model, seeding.torch_generator(tc.stream, "fitness", "init"))
    return model, d_syn, t_gen


def _holdout_set(pol: Policy, tc: TrialConfig) -> np.ndarray | None:
    """``fitness.holdout`` shapes of the policy that training never sees (None for 0), drawn
    from their own stream (``derive_int(stream, "fitness", "holdout")``), so D_syn, the
    weights and the training are those of a trial without them, to the last bit."""
    if not tc.holdout:
        return None
    return generate_points(pol, tc.holdout, tc.spec.points, seeding.derive_int(tc.stream, "fitness", "holdout"),
                           workers=int(tc.synth.get("workers", 1) or 1), space=tc.space,
                           union=str(tc.synth.get("union", "fast")))


def _initial_average(model, tc: TrialConfig, ck: Mapping[str, Any] | None, resume, device: str):
    """The weight average a trial starts from (``fitness.ema`` > 0; else None): the initial
    weights, or the average stored in the checkpoint it continues."""
    if not tc.ema > 0:
        return None
    averaged = copy.deepcopy(model)
    if ck is not None:
        if ck.get("ema") is None:
            raise InputError(f"{resume}: checkpoint holds no weight average (fitness.ema)")
        averaged.load_state_dict(ck["ema"])
    averaged.to(device)
    return averaged


def _score_plan(tc: TrialConfig, start: int, score_at: Sequence[int], ck: Mapping[str, Any] | None,
                resume) -> tuple[dict[int, float], list[int], list[int]]:
    """(scores known so far, the iterations whose fitness is reported on the way, the
    iterations D_tgt must be scored at): a resumed trial gets the scores of the run it
    continues (a tail may reach back into it)."""
    scores: dict[int, float] = {int(k): float(v) for k, v in ((ck or {}).get("scores") or {}).items()}
    wanted = sorted({int(t) for t in score_at if start < int(t) < tc.iterations})
    needed = sorted({p for t in [*wanted, tc.iterations] for p in tc.tail_points(t)})
    missing = [p for p in needed if p <= start and p not in scores]
    if missing:
        raise InputError(f"{resume}: fitness.tail needs D_tgt scores at iterations {missing}, before the "
                         f"checkpoint's iteration {start}, which it does not hold")
    return scores, wanted, needed


class _Scorer:
    """``on_score`` of a trial's training: scores D_tgt on the way (the scored model: the
    average with fitness.ema, else the last weights) into ``scores``; for the iterations
    reported, also the last weights' score (``last_at``) and the seconds a trial stopping
    there would have taken (``seconds_at``, scoring on the way excluded).

    With held-out shapes (``fitness.holdout``) the scored model's Chamfer on them is kept
    beside D_tgt's (``target_at``, ``holdout_at`` for the iterations reported), and under
    ``fitness.score: relative`` a score is their ratio, D_tgt over held-out: how much worse
    the surrogate reconstructs the target than unseen shapes of its own training
    distribution, which does not fall just because training went on."""

    def __init__(self, d_tgt: np.ndarray, tc: TrialConfig, device: str, averaged, scores: dict[int, float],
                 reported: set[int], t_start: float, holdout: np.ndarray | None = None):
        self.d_tgt, self.eval_batch, self.device, self.averaged = d_tgt, tc.eval_batch, device, averaged
        self.holdout, self.mode = holdout, tc.score
        self.relative = tc.score != "target"  # the score needs the held-out Chamfer
        self.scores, self.reported, self.t_start = scores, reported, t_start
        self.last_at: dict[str, float] = {}
        self.target_at: dict[str, float] = {}
        self.holdout_at: dict[str, float] = {}
        self.target_scores: dict[int, float] = {}  # D_tgt's Chamfer at every score point (the scored model)
        self.holdout_scores: dict[int, float] = {}  # the held-out shapes' Chamfer where it was measured
        self.seconds_at: dict[str, float] = {}
        self.scoring = 0.0  # seconds spent scoring on the way (not part of a shorter trial)

    def chamfer(self, model, data: np.ndarray | None = None) -> float:
        """Mean Chamfer x1e3 of ``model`` on D_tgt (or on ``data``)."""
        data = self.d_tgt if data is None else data
        return float((evaluate_chamfer(model, data, self.eval_batch, self.device) * SCALE).mean())

    def measure(self, model, with_holdout: bool) -> tuple[float, float | None]:
        """(D_tgt Chamfer, held-out Chamfer or None) of ``model``; the held-out one only
        when the score needs it or ``with_holdout`` (an iteration reported)."""
        target = self.chamfer(model)
        if self.holdout is None or not (self.relative or with_holdout):
            return target, None
        return target, self.chamfer(model, self.holdout)

    def score(self, target: float, held: float | None) -> float:
        """A score from `measure`: D_tgt's Chamfer, under ``fitness.score: relative`` its
        ratio to the held-out shapes' Chamfer, under ``holdout`` the held-out Chamfer alone."""
        if self.mode == "relative":
            return target / held
        return held if self.mode == "holdout" else target

    def __call__(self, it: int, m) -> None:
        s0 = time.perf_counter()
        reported = it in self.reported
        # the held-out Chamfer is kept for the scored model only: of the last weights when they are scored
        t_last, h_last = self.measure(m, reported and self.averaged is None)
        last = self.score(t_last, h_last)
        t_s, h_s = (t_last, h_last) if self.averaged is None else self.measure(self.averaged, reported)
        self.scores[it] = self.score(t_s, h_s)
        self.target_scores[it] = t_s
        if h_s is not None:
            self.holdout_scores[it] = h_s
        if reported and h_s is not None:
            self.target_at[str(it)], self.holdout_at[str(it)] = t_s, h_s
        s1 = time.perf_counter()
        if reported:
            self.last_at[str(it)] = last
            # what an `it`-iteration trial would have taken (without train_fitness)
            self.seconds_at[str(it)] = s1 - self.t_start - self.scoring
        self.scoring += s1 - s0

    def fitness(self, t: int, tc: TrialConfig) -> float:
        """The fitness at t: the mean of the scores at the tail points of t (t itself when tail = 1)."""
        pts = tc.tail_points(t)
        return float(sum(self.scores[p] for p in pts) / len(pts))

    def fitness_target(self, t: int, tc: TrialConfig) -> float | None:
        """The fitness at t under ``fitness.score: target`` (the tail mean of D_tgt's Chamfer),
        whatever the score; None where a resumed relative trial lacks a tail point's Chamfer."""
        if not self.relative:
            return self.fitness(t, tc)
        pts = tc.tail_points(t)
        if any(p not in self.target_scores for p in pts):
            return None
        return float(sum(self.target_scores[p] for p in pts) / len(pts))

    def fitness_holdout(self, t: int, tc: TrialConfig) -> float | None:
        """The fitness at t under ``fitness.score: holdout`` (the tail mean of the held-out
        shapes' Chamfer: the target-free control), from the same training; None where a
        tail point's held-out Chamfer was not measured (no holdout, or a ``target`` score)."""
        pts = tc.tail_points(t)
        if any(p not in self.holdout_scores for p in pts):
            return None
        return float(sum(self.holdout_scores[p] for p in pts) / len(pts))


@dataclass
class _TrialRun:
    """What training and scoring one trial produced (`_train_and_score`)."""

    start: int  # the iteration it continued from (0: from scratch)
    wanted: list[int]  # iterations (< fitness.iterations) whose fitness is reported too
    scorer: _Scorer
    train: dict[str, Any]  # `train_surrogate`'s result
    per_rot: np.ndarray  # the final D_tgt scores, one per rotation (x1e3)
    train_fit: float | None
    timings: dict[str, float]
    peak_cuda: float | None
    num_params: int


def _final_scores(model, averaged, d_syn: np.ndarray, tc: TrialConfig, scorer: _Scorer, device: str,
                  checkpoint, key: str, optimizer_state) -> tuple[np.ndarray, float | None]:
    """(the final D_tgt scores per rotation x1e3, the score on D_syn's first shapes or None)
    after training; writes the checkpoint when one is asked for."""
    it = tc.iterations
    scored = averaged if averaged is not None else model
    per_rot = evaluate_chamfer(scored, scorer.d_tgt, tc.eval_batch, device) * SCALE
    target = float(per_rot.mean())
    held = scorer.chamfer(scored, scorer.holdout) if scorer.holdout is not None else None
    scorer.scores[it] = scorer.score(target, held)
    scorer.target_scores[it] = target
    if held is not None:
        scorer.holdout_scores[it] = held
    if held is not None:
        scorer.target_at[str(it)], scorer.holdout_at[str(it)] = target, held
    scorer.last_at[str(it)] = scorer.score(*scorer.measure(model, False)) if averaged is not None else scorer.scores[it]
    if checkpoint is not None:
        save_checkpoint(checkpoint, key=key, iteration=it, model=model, optimizer_state=optimizer_state,
                        d_syn=d_syn, ema=averaged.state_dict() if averaged is not None else None,
                        scores={str(k): v for k, v in sorted(scorer.scores.items())} if tc.tail > 1 else None)
    train_fit = (float(evaluate_chamfer(scored, d_syn[:tc.train_eval], tc.eval_batch, device).mean() * SCALE)
                 if tc.train_eval else None)
    return per_rot, train_fit


def _train_and_score(pol: Policy, tc: TrialConfig, config: Mapping[str, Any], seed: int, device: str,
                     t_start: float, progress: Progress | None, score_at: Sequence[int], checkpoint,
                     resume) -> _TrialRun:
    """`run_trial`'s work under its torch settings: target, D_syn, training, scores."""
    import torch

    # the target first: a bad target file fails before any long work
    t0 = time.perf_counter()
    d_tgt = make_target(tc.target_path, tc.rotations, tc.target_points, tc.target_seed)
    t_target = time.perf_counter() - t0
    key = _checkpoint_key(pol, seed, config)
    ck = load_checkpoint(resume, key) if resume else None
    start = int(ck["iteration"]) if ck else 0
    if start > tc.iterations:
        raise InputError(f"{resume}: checkpoint at iteration {start}, beyond fitness.iterations={tc.iterations}")
    model, d_syn, t_gen = _initial_state(pol, tc, ck, progress)
    t0 = time.perf_counter()
    holdout = _holdout_set(pol, tc)
    t_gen += time.perf_counter() - t0
    averaged = _initial_average(model, tc, ck, resume, device)
    model.to(device)
    scores, wanted, needed = _score_plan(tc, start, score_at, ck, resume)
    scorer = _Scorer(d_tgt, tc, device, averaged, scores, set(wanted), t_start, holdout)
    tr = train_surrogate(model, d_syn, iterations=tc.iterations, batch_size=tc.batch_size, lr=tc.lr,
                         seed=seeding.derive_int(tc.stream, "fitness", "train"), device=device,
                         log_every=tc.log_every, progress=progress,
                         score_at=[p for p in needed if start < p < tc.iterations], on_score=scorer,
                         start_iteration=start, optimizer_state=ck["optimizer"] if ck else None,
                         keep_optimizer=checkpoint is not None, averaged=averaged, ema=tc.ema,
                         lr_schedule=tc.lr_schedule, lr_final=tc.lr_final)
    t0 = time.perf_counter()
    per_rot, train_fit = _final_scores(model, averaged, d_syn, tc, scorer, device, checkpoint, key,
                                       tr.get("optimizer_state"))
    t_eval = time.perf_counter() - t0
    if progress:  # the fitness (tail mean), not only the last score
        progress("evaluate", len(d_tgt), len(d_tgt), {"fitness": scorer.fitness(tc.iterations, tc)})
    peak_cuda = (torch.cuda.max_memory_allocated(device) / 1e6) if device.startswith("cuda") else None
    timings = {"target_s": t_target, "generate_s": t_gen, "train_s": tr["seconds"], "evaluate_s": t_eval}
    return _TrialRun(start, wanted, scorer, tr, per_rot, train_fit, timings, peak_cuda, count_parameters(model))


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
    repeats = fit_repeats(config)
    if repeats > 1:
        if checkpoint is not None or resume is not None:
            raise InputError("fitness.repeats > 1 averages independent trainings, which cannot be checkpointed or "
                             "resumed (search.rungs needs fitness.repeats: 1)")
        return _repeated_trial(pol, target, config, seed, repeats, progress, score_at, t_start)
    if fitness_score(config) == "registration":
        from .fitness_registration import run_registration_trial  # lazy: loads the registration networks

        return run_registration_trial(pol, target, config, seed, progress, score_at=score_at, checkpoint=checkpoint,
                                      resume=resume, t_start=t_start)
    tc = trial_config(config, seed, target)
    device = pick_device(config.get("device", "auto"))
    threads = trial_threads(config)
    with _torch_settings(device, threads):
        run = _train_and_score(pol, tc, config, seed, device, t_start, progress, score_at, checkpoint, resume)
    return _trial_record(pol, tc, config, seed, device, threads, t_start, run)


def check_config(config: Mapping[str, Any]) -> None:
    """Refuse (`InputError`) fitness settings no trial could run, before a search starts its
    first trial: otherwise each trial would fail alone and the search end without a policy."""
    placeholder = "(the search's target)"  # the target file is checked by the search itself
    if fitness_score(config) == "registration":
        from .fitness_registration import registration_trial_config  # lazy: loads the registration networks

        registration_trial_config(config, 0, placeholder)
    else:
        trial_config(config, 0, placeholder)
        fit_repeats(config)


def fitness_unit(config: Mapping[str, Any]) -> str:
    """What a fitness value under ``config`` measures (``fitness.score``), for tables and
    messages: D_tgt's Chamfer x 10^3, or its ratio to the held-out shapes' Chamfer."""
    return {"relative": "D_tgt / held-out Chamfer", "holdout": "held-out Chamfer x10^3 (target-free control)",
            "registration": "target views' mean rotation error / max_error_deg (eq. 1)"}.get(
        fitness_score(config), "Chamfer x10^3")


def fit_repeats(config: Mapping[str, Any]) -> int:
    """``fitness.repeats`` of a config, checked (1 when absent)."""
    fit = dict(config.get("fitness") or {})
    return _pos_int(fit, "repeats", "fitness") if "repeats" in fit else 1


def repeat_seeds(config: Mapping[str, Any], seed: int, repeats: int) -> list[tuple[int, int]]:
    """(trial seed, search seed) of each of ``repeats`` trainings of a repeated trial: the
    first is the trial itself; repeat r > 0 draws its streams from
    ``seeding.derive_int(seed, "repeat", r)``, or under ``fitness.crn`` from the search
    seed derived the same way (so that crn repeats differ too)."""
    base = int(config.get("seed", 0) or 0)
    out = [(seed, base)]
    for r in range(1, repeats):
        out.append((seed, seeding.derive_int(base, "repeat", r)) if (config.get("fitness") or {}).get("crn")
                   else (seeding.derive_int(seed, "repeat", r), base))
    return out


def _repeated_trial(pol: Policy, target, config: Mapping[str, Any], seed: int, repeats: int,
                    progress: Progress | None, score_at: Sequence[int], t_start: float) -> dict[str, Any]:
    """`run_trial` with ``fitness.repeats`` = n > 1: n independent trainings (own D_syn,
    initial weights and batches; `repeat_seeds`), each scored as a one-repeat trial; the
    fitness and every ``fitness_at`` / ``fitness_last_at`` value is their mean, the first
    training's record carries the rest (curve, train_fitness, ...), ``repeats`` lists each
    training's seed, fitness and seconds, and ``seconds`` / ``seconds_at`` add up."""
    recs = []
    for trial_seed, search_seed in repeat_seeds(config, seed, repeats):
        cfg = copy.deepcopy(dict(config))
        cfg["fitness"] = {**dict(cfg.get("fitness") or {}), "repeats": 1}
        cfg["seed"] = search_seed
        recs.append(run_trial(pol, target, cfg, trial_seed, progress, score_at=score_at))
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
    out["config"] = {**out["config"], "fitness": dict(config.get("fitness") or {})}
    out["provenance"] = provenance(kind="fitness_trial", policy=pol.to_dict(), seed=seed,
                                   config_hash=config_hash(dict(config)), repeats=repeats,
                                   torch=recs[0]["provenance"].get("torch"))
    return out


def _trial_record(pol: Policy, tc: TrialConfig, config: Mapping[str, Any], seed: int, device: str, threads: int,
                  t_start: float, run: _TrialRun) -> dict[str, Any]:
    """`run_trial`'s JSON-ready result (see there)."""
    import torch

    used = {k: config.get(k) for k in ("preset", "device", "threads")}
    used.update({"synth": dict(tc.synth), "target": dict(tc.target), "surrogate": tc.spec.to_dict(),
                 "fitness": dict(tc.fitness)})
    fitness_at = {str(t): run.scorer.fitness(t, tc) for t in [*run.wanted, tc.iterations]}
    fitness = fitness_at[str(tc.iterations)]
    if not math.isfinite(fitness):
        raise FloatingPointError("the fitness is not finite (training diverged)")
    seconds_at = run.scorer.seconds_at
    seconds_at[str(tc.iterations)] = time.perf_counter() - t_start - run.scorer.scoring
    return {
        "fitness": fitness,
        "fitness_at": fitness_at,
        "fitness_last_at": run.scorer.last_at,
        "fitness_score": tc.score,
        "fitness_target": run.scorer.fitness_target(tc.iterations, tc),
        "fitness_holdout": run.scorer.fitness_holdout(tc.iterations, tc),
        **({"target_at": run.scorer.target_at, "holdout_at": run.scorer.holdout_at} if tc.holdout else {}),
        "seconds_at": seconds_at,
        "crn": tc.crn,
        "stream_seed": tc.stream,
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
        "threads": threads,
        "num_params": run.num_params,
        "target": {"path": str(tc.target_path), "rotations": tc.rotations, "points": tc.target_points,
                   "seed": tc.target_seed},
        "config": used,
        "provenance": provenance(kind="fitness_trial", policy=pol.to_dict(), seed=seed,
                                 config_hash=config_hash(dict(config)), torch=torch.__version__),
    }
