"""BOP's one-to-one matching of pose estimates to ground-truth instances, and recalls.

Within one image and one object id, the estimates are taken in decreasing score order
(only the ``n_top`` best, ``n_top`` = the target's ``inst_count``); each is matched to the
not-yet-matched ground truth with the lowest error among those whose error is below
the correctness threshold. Recall = matched targets / targets (BOP'19), and
``AR_X`` is the recall averaged over the thresholds of X (and over the VSD taus).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np


def match_greedy(errors: np.ndarray, scores: np.ndarray, threshold: float, n_top: int = 0) -> np.ndarray:
    """Greedy BOP matching for one (image, object) group.

    Args:
        errors: (E, G) error of each estimate w.r.t. each ground truth.
        scores: (E,) confidences; higher first (ties keep the input order).
        threshold: an estimate is correct for a GT when its error is strictly below.
        n_top: keep only the n_top best-scored estimates (0 = all).

    Returns:
        (E,) int array: the matched GT index of each estimate, -1 when unmatched.
    """
    errors = np.asarray(errors, dtype=np.float64)
    E, G = errors.shape
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    if n_top > 0:
        order = order[:n_top]
    out = np.full(E, -1, dtype=np.int64)
    taken = np.zeros(G, dtype=bool)
    for e in order:
        cand = np.where(~taken & (errors[e] < threshold), errors[e], np.inf)
        if G and np.isfinite(cand.min()):
            g = int(np.argmin(cand))
            taken[g] = True
            out[e] = g
    return out


@dataclasses.dataclass
class Group:
    """Errors of the estimates of one method for one (scene, image, object).

    ``errors[name]`` is (E, G) or, for VSD, (E, G, n_taus); ``n_targets`` is how many of
    the G ground truths are targets (BOP'19 ``inst_count``, at most G).
    """

    errors: dict[str, np.ndarray]
    scores: np.ndarray
    n_targets: int
    n_top: int


def recall(groups: Sequence[Group], name: str, threshold: float, tau_index: int | None = None) -> float:
    """BOP recall of error ``name`` at ``threshold`` over all groups (0 when no targets)."""
    tp = 0
    targets = 0
    for g in groups:
        targets += g.n_targets
        if len(g.scores) == 0:
            continue
        err = g.errors[name]
        if tau_index is not None:
            err = err[:, :, tau_index]
        m = match_greedy(err, g.scores, threshold, g.n_top)
        tp += min(int((m >= 0).sum()), g.n_targets)
    return tp / targets if targets else 0.0


def average_recall(groups: Sequence[Group], name: str, thresholds: Sequence[float], n_taus: int = 0) -> tuple[float, np.ndarray]:
    """(mean recall, recalls array (len(thresholds),) or (n_taus, len(thresholds)))."""
    if n_taus:
        r = np.array([[recall(groups, name, th, k) for th in thresholds] for k in range(n_taus)])
    else:
        r = np.array([recall(groups, name, th) for th in thresholds])
    return float(r.mean()) if r.size else 0.0, r
