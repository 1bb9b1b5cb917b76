"""The Match-Normalised frame the networks see, and poses in and out of it.

Match Normalization (Dang et al. 2022): each cloud is centred on its own centroid and
both are divided by one scale taken from the source (the largest absolute centred
source coordinate), so the target is measured in the units of the model. `normalise`
/ `denormalise_pose` convert between that frame and metres; `predict_poses` runs a
network on metric clouds through it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ...array_checks import check_shape
from .registry import NetSpec


class Normalised(NamedTuple):
    """Clouds in the Match-Normalised frame and what undoes it.

    src: (B,N,3); tgt: (B,M,3); cs, ct: (B,3) centroids (input units); s: (B,) scale.
    """

    src: Any
    tgt: Any
    cs: Any
    ct: Any
    s: Any


def normalise(src, tgt, eps: float = 1e-9) -> Normalised:
    """Centre each cloud on its centroid, divide both by the source's max |coordinate|."""
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)
    cs = src.mean(dim=1)
    ct = tgt.mean(dim=1)
    xs = src - cs[:, None]
    s = xs.abs().flatten(1).amax(dim=1).clamp_min(eps)
    return Normalised(xs / s[:, None, None], (tgt - ct[:, None]) / s[:, None, None], cs, ct, s)


def normalise_pose(R, t, n: Normalised):
    """Ground truth (R, t) in input units -> translation in the normalised frame."""
    return ((R @ n.cs[..., None]).squeeze(-1) + t - n.ct) / n.s[:, None]


def denormalise_pose(R, t_n, n: Normalised):
    """(R, t) in the normalised frame -> translation in input units."""
    return n.s[:, None] * t_n + n.ct - (R @ n.cs[..., None]).squeeze(-1)


def to_matrix(R, t) -> np.ndarray:
    """(B,3,3), (B,3) tensors -> (B,4,4) float64 NumPy."""
    dims = check_shape(R, "B 3 3", "R")
    check_shape(t, "B 3", "t", dims)
    R = R.detach().double().cpu().numpy()
    t = t.detach().double().cpu().numpy()
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T


def predict_poses(spec: NetSpec, model, src, tgt, features=None) -> tuple[np.ndarray, np.ndarray]:
    """Batched poses (B,4,4) float64 in input units and confidences (B,) for metric clouds.

    ``features``: (source (B,N,F), target (B,M,F)) point features for networks that take
    them from outside (``features: fpfh_dense``), else None.
    """
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)
    if features is not None:
        check_shape(features[0], "B N F", "source features", dims)
        check_shape(features[1], "B M F", "target features", dims)
    import torch

    with torch.no_grad():
        n = normalise(src, tgt)
        extra = {} if features is None else {"features": features}
        R, t_n, conf = spec.predict(model, n.src, n.tgt, **extra)
        t = denormalise_pose(R.to(n.s.dtype), t_n.to(n.s.dtype), n)
    return to_matrix(R, t), conf.detach().double().cpu().numpy()
