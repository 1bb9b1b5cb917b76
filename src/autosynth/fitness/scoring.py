"""A surrogate trial's scores: D_tgt's Chamfer (and the held-out shapes') at each score point.

One step, `Scorer.score_point`, measures a point, on the way through training
(``score_at``, ``fitness.tail``) and after its last iteration alike, and the fitness of a
t-iteration trial is the mean of its scores at the tail points of t (`Scorer.fitness`).
"""

from __future__ import annotations

import time

import numpy as np

from .settings import FitnessOptions
from .training import SCALE, evaluate_chamfer


class Scorer:
    """The scores of one trial. The scored model is the weight average with fitness.ema,
    else the last weights; for the iterations reported the last weights' score is kept too
    (``last_at``) and the seconds a trial stopping there would have taken (``seconds_at``,
    scoring on the way excluded).

    With held-out shapes (``fitness.holdout``) the scored model's Chamfer on them is kept
    beside D_tgt's (``target_at``, ``holdout_at`` for the iterations reported), and under
    ``fitness.score: relative`` a score is their ratio, D_tgt over held-out: how much worse
    the surrogate reconstructs the target than unseen shapes of its own training
    distribution, which does not fall just because training went on; under ``holdout`` it is
    the held-out Chamfer alone (the target-free control)."""

    def __init__(self, d_tgt: np.ndarray, fit: FitnessOptions, eval_batch: int, device: str, averaged,
                 scores: dict[int, float], reported: set[int], t_start: float, holdout: np.ndarray | None = None):
        self.d_tgt, self.fit, self.eval_batch, self.device, self.averaged = d_tgt, fit, eval_batch, device, averaged
        self.holdout, self.mode = holdout, fit.score
        self.relative = fit.score != "target"  # the score needs the held-out Chamfer
        self.scores, self.reported, self.t_start = scores, reported, t_start
        self.last_at: dict[str, float] = {}
        self.target_at: dict[str, float] = {}
        self.holdout_at: dict[str, float] = {}
        self.target_scores: dict[int, float] = {}  # D_tgt's Chamfer at every score point (the scored model)
        self.holdout_scores: dict[int, float] = {}  # the held-out shapes' Chamfer where it was measured
        self.seconds_at: dict[str, float] = {}
        self.scoring = 0.0  # seconds spent scoring on the way (not part of a shorter trial)

    def _measure(self, model, with_holdout: bool) -> tuple[np.ndarray, float | None]:
        """(D_tgt Chamfer x1e3 per cloud, held-out mean Chamfer x1e3 or None) of ``model``;
        the held-out one only when the score needs it or ``with_holdout``."""
        per_cloud = evaluate_chamfer(model, self.d_tgt, self.eval_batch, self.device) * SCALE
        if self.holdout is None or not (self.relative or with_holdout):
            return per_cloud, None
        held = float((evaluate_chamfer(model, self.holdout, self.eval_batch, self.device) * SCALE).mean())
        return per_cloud, held

    def _score(self, target: float, held: float | None) -> float:
        if self.mode == "relative":
            return target / held
        return held if self.mode == "holdout" else target

    def score_point(self, it: int, model, final: bool = False) -> np.ndarray:
        """Score iteration ``it`` (``final``: the trial's last, always reported, not counted as
        scoring on the way); returns the scored model's D_tgt Chamfer per rotation (x1e3)."""
        s0 = time.perf_counter()
        reported = final or it in self.reported
        # the held-out Chamfer is kept for the scored model only: of the last weights when they are scored
        t_last, h_last = self._measure(model, reported and self.averaged is None)
        last = self._score(float(t_last.mean()), h_last)
        t_s, h_s = (t_last, h_last) if self.averaged is None else self._measure(self.averaged, reported)
        target = float(t_s.mean())
        self.scores[it] = self._score(target, h_s)
        self.target_scores[it] = target
        if h_s is not None:
            self.holdout_scores[it] = h_s
            if reported:
                self.target_at[str(it)], self.holdout_at[str(it)] = target, h_s
        if reported:
            self.last_at[str(it)] = last
        if not final:
            s1 = time.perf_counter()
            if reported:  # what an `it`-iteration trial would have taken (without train_fitness)
                self.seconds_at[str(it)] = s1 - self.t_start - self.scoring
            self.scoring += s1 - s0
        return t_s

    def __call__(self, it: int, model) -> None:
        """``on_score`` of `autosynth.fitness.training.train_surrogate`."""
        self.score_point(it, model)

    def _tail_mean(self, t: int, values: dict[int, float]) -> float | None:
        pts = self.fit.tail_points(t)
        if any(p not in values for p in pts):
            return None
        return float(sum(values[p] for p in pts) / len(pts))

    def fitness(self, t: int) -> float:
        """The fitness at t: the mean of the scores at the tail points of t (t itself when tail = 1)."""
        pts = self.fit.tail_points(t)
        return float(sum(self.scores[p] for p in pts) / len(pts))

    def fitness_target(self, t: int) -> float | None:
        """The fitness at t under ``fitness.score: target`` (the tail mean of D_tgt's Chamfer),
        whatever the score; None where a resumed relative trial lacks a tail point's Chamfer."""
        return self.fitness(t) if not self.relative else self._tail_mean(t, self.target_scores)

    def fitness_holdout(self, t: int) -> float | None:
        """The fitness at t under ``fitness.score: holdout`` (the tail mean of the held-out
        shapes' Chamfer: the target-free control), from the same training; None where a
        tail point's held-out Chamfer was not measured (no holdout, or a ``target`` score)."""
        return self._tail_mean(t, self.holdout_scores)
