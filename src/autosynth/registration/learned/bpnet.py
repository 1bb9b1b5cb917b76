"""BPNet with Match Normalization (Dang, Wang, Guo, Salzmann, ECCV 2022): its network, its
loss and its config (``registration.bpnet``), and the choice of network by ``learned``.

Its parts live beside it: the Match-Normalised DGCNN in `matchnorm`, the pose heads in
`poses`, the FPFH metric in `fpfh_metric`, and the shared ops (kNN, centred cosine,
Sinkhorn, compiled kernels) under `autosynth.nn`.

What ``train bpnet`` trains is ``registration.bpnet.learned`` (reports name it from the
checkpoint: `autosynth.labels.network_name`):

* ``dgcnn`` ("BPNet"): BPNet's own network, described below; the ``paper`` and ``smoke``
  presets (coordinates in, SVD pose). With ``features: fpfh_dense`` its score is a residual
  (gain starting at 0) on the dense-FPFH cosine.
* ``fpfh_metric`` ("FPFH-metric"): **what ``quick`` and ``cpu`` train**. No DGCNN, no Match
  Normalization, no attention: a learned metric on each point's dense FPFH in front of
  BPNet's Sinkhorn head, its own network class (`autosynth.registration.learned.fpfh_metric`,
  which `build` picks); the pose is RANSAC on the matches, then ICP.
* ``metric_dgcnn`` ("FPFH-metric+BPNet"): BPNet's network refining the metric: the DGCNN (+
  attention) reads the metric's 33 output bins and adds its score to the metric's with a gain
  starting at 0, so the untrained network is exactly the metric; ``train --init`` of an
  ``fpfh_metric`` run gives it that run's metric (`metric_start`, `metric_state`).

Architecture of BPNet's network (reference sizes in brackets; all come from the config):

* DGCNN embedding on a *static* kNN graph of the coordinates (k [20]): edge features
  ``(x_j, x_i)``, four shared edge MLPs of widths [64, 64, 128, 256], each followed by
  Match Normalization, BatchNorm and ReLU and max-pooled over the neighbours; the four
  pooled features are concatenated and mapped to [512] channels (MN, BN, ReLU).
* Match Normalization: every layer's source features are divided by the source's
  largest absolute feature value and the target's features by the *same* number; then
  each cloud is centred per channel on its own mean.
* A one-layer transformer (encoder + decoder, [4] heads, feed-forward [1024], pre-norm,
  no dropout, `torch.nn.Transformer`) run both ways with shared weights, added to the
  embeddings, then ReLU.
* Scores ``<f_i, g_j> / sqrt(d)``, divided by the temperature ``lam`` [0.5], augmented
  with a dustbin row and column of constant score ``dustbin`` [0.01], and a log-domain
  Sinkhorn [50 iterations].
* Loss: negative log-likelihood of mutual-nearest-neighbour labels (pairs closer than
  ``match_radius`` [0.05] in the normalised frame after applying the ground truth;
  unmatched points go to the dustbins).
* Pose: each target point takes its most likely source point; matches to the dustbin
  or with probability <= ``min_confidence`` [0.02] are dropped; rigid SVD on the rest;
  optional ICP refinement (Open3D) in the Registrar.

Choices where the reference code has quirks (documented on purpose):

* BatchNorm: the reference uses batch statistics also at test time
  (``track_running_stats=False``), so a pair's result depends on the other pairs in the
  batch. Here BatchNorm keeps running statistics and uses them in eval mode, so one
  pair always gives the same pose. Because sources (whole objects) and targets
  (partial views) have different feature statistics and each is normalised with its
  own batch statistics in training, every layer has *two* BatchNorms, one for the
  source role and one for the target role; a single shared one would, in eval mode,
  apply the average of both and break the trained network (measured on a 4-pair
  overfit set: median rotation error 59 deg with one shared BatchNorm, 5 deg with batch
  statistics).
* Centring 4-D edge features: the reference reshapes (B, C, N, k) into (B, C*k, N)
  with a raw ``view`` before centring, which mixes channels and neighbours. Here each
  channel is centred over all its N*k edge entries.
* Sinkhorn: the reference multiplies the log-marginals by the temperature and gives the
  dustbins unequal total mass. Here it is the standard entropic OT with marginals
  ``[1]*N + [M]`` for rows and ``[1]*M + [N]`` for columns (equal totals N+M), and
  the returned log-assignment is scaled so real rows sum to 1 (`autosynth.nn.assignment`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from ...array_checks import check_shape
from ...errors import InputError
from ...nn.assignment import centred_cosine, sinkhorn
from ..base import register_method
from . import models
from .descriptors import check_scales
from .fpfh_metric import FPFHMetric, FPFHMetricNet
from .matchnorm import MatchNormDGCNN
from .poses import pose_from_assignment, pose_ransac

DEFAULTS: dict[str, Any] = {
    "k": 20,
    "widths": [64, 64, 128, 256],
    "embedding": 512,
    "heads": 4,
    "ff": 1024,
    "lam": 0.5,
    "dustbin": 0.01,
    "sinkhorn_iters": 50,
    "match_radius": 0.05,
    "min_confidence": 0.02,
    "icp_refine": False,
    "icp_distance": 0.1,
    "features": "xyz",
    "fpfh_radius": [0.25, 0.5],
    "pose": "svd",
    "ransac_distance": 0.1,
    "ransac_iterations": 20000,
    "context": True,
    "learned": "dgcnn",
    "metric_hidden": 64,
    "fpfh_scales": [1.0],
}


FEATURES = ("xyz", "fpfh", "fpfh_dense")


#: the learned paths (``registration.bpnet.learned``): BPNet's network, the FPFH metric, the metric
#: refined by BPNet's network; `build` picks the network class of each (`_network_class`)
LEARNED = ("dgcnn", "fpfh_metric", "metric_dgcnn")


#: the learned paths that hold an `FPFHMetric` (``metric.*``, ``log_beta``): ``metric_dgcnn`` can start from a
#: trained ``fpfh_metric`` (`metric_state`)
METRIC_PATHS = ("fpfh_metric", "metric_dgcnn")


POSES = ("svd", "ransac")


def match_labels(src_gt, tgt, radius: float):
    """Mutual-nearest-neighbour labels with dustbins, (B, N+1, M+1) float.

    ``src_gt`` (B,N,3) is the source moved by the ground truth, ``tgt`` (B,M,3). Entry
    (i, j) is 1 when j is i's nearest target point, i is j's nearest source point and
    they are closer than ``radius``; a row (column) with no match gets 1 in the dustbin
    column (row); the corner stays 0.
    """
    dims = check_shape(src_gt, "B N 3", "src_gt")
    check_shape(tgt, "B M 3", "tgt", dims)
    B, N, _ = src_gt.shape
    M = tgt.shape[1]
    d = torch.cdist(src_gt, tgt)  # (B, N, M)
    nn_row = d.argmin(dim=2)  # (B, N)
    nn_col = d.argmin(dim=1)  # (B, M)
    mutual = torch.gather(nn_col, 1, nn_row) == torch.arange(N, device=d.device)[None]
    close = torch.gather(d, 2, nn_row[..., None]).squeeze(-1) < radius
    ok = mutual & close
    lab = torch.zeros(B, N + 1, M + 1, dtype=src_gt.dtype, device=d.device)
    bi, ii = torch.nonzero(ok, as_tuple=True)
    lab[bi, ii, nn_row[bi, ii]] = 1.0
    lab[:, :N, M] = (lab[:, :N, :M].sum(2) == 0).to(lab.dtype)
    lab[:, N, :M] = (lab[:, :N, :M].sum(1) == 0).to(lab.dtype)
    return lab


def match_labels_naive(src_gt: np.ndarray, tgt: np.ndarray, radius: float) -> np.ndarray:
    """Reference loop implementation of `match_labels` (NumPy)."""
    dims = check_shape(src_gt, "B N 3", "src_gt")
    check_shape(tgt, "B M 3", "tgt", dims)
    B, N, _ = src_gt.shape
    M = tgt.shape[1]
    lab = np.zeros((B, N + 1, M + 1))
    for b in range(B):
        d = np.linalg.norm(src_gt[b][:, None] - tgt[b][None], axis=-1)
        for i in range(N):
            j = int(np.argmin(d[i]))
            if int(np.argmin(d[:, j])) == i and d[i, j] < radius:
                lab[b, i, j] = 1
        for i in range(N):
            if lab[b, i, :M].sum() == 0:
                lab[b, i, M] = 1
        for j in range(M):
            if lab[b, :N, j].sum() == 0:
                lab[b, N, j] = 1
    return lab


def nll_loss(log_p, labels):
    """Mean over the batch of ``-sum(labels * log P) / sum(labels)``."""
    check_shape(labels, "B N1 M1", "labels", check_shape(log_p, "B N1 M1", "log_p"))
    return (-(log_p * labels).sum(dim=(1, 2)) / labels.sum(dim=(1, 2)).clamp_min(1.0)).mean()


class BPNet(nn.Module):
    """BPNet on Match-Normalised clouds (`models.normalise`); built from a full config
    (`DEFAULTS`, through `build`).

    ``naive = True`` (`set_naive`) runs the reference form of every layer on the same
    weights: concatenated edge features, separate Match Normalization and BatchNorm, the
    default attention kernel and the log-domain Sinkhorn.
    """

    def __init__(self, cfg: dict):
        super().__init__()
        emb = int(cfg["embedding"])
        if emb % int(cfg["heads"]):
            raise InputError(f"registration.bpnet.embedding ({emb}) must be divisible by heads ({cfg['heads']})")
        learned = check_head(cfg)
        if learned == "fpfh_metric":
            raise InputError("registration.bpnet.learned: fpfh_metric is its own network (fpfh_metric.FPFHMetricNet, "
                             "which build picks), not BPNet's")
        if learned in METRIC_PATHS and cfg["features"] != "fpfh_dense":
            raise InputError(f"registration.bpnet.learned: {learned} learns a metric on the dense FPFH and needs "
                             f"features: fpfh_dense, got features: {cfg['features']}")
        scales = check_scales(cfg.get("fpfh_scales", [1.0]))
        if len(scales) > 1 and learned not in METRIC_PATHS:
            raise InputError("registration.bpnet.fpfh_scales: more than one scale needs learned: fpfh_metric or "
                             f"metric_dgcnn (the dgcnn path reads the base histogram only), got learned: {learned}")
        self.cfg = dict(cfg)
        self.register_buffer("dustbin", torch.tensor(float(cfg["dustbin"])))
        self.naive = False
        # metric_dgcnn: the metric first (so its initial weights are those of fpfh_metric with the same
        # seed), then BPNet's network on the metric's 33 output bins, as a residual on the metric's score
        self.metric = FPFHMetric(33, int(cfg.get("metric_hidden", 64)), len(scales)) if learned == "metric_dgcnn" else None
        self.emb = MatchNormDGCNN(cfg["k"], cfg["widths"], emb, cfg["features"], cfg["fpfh_radius"])
        heads, ff = int(cfg["heads"]), int(cfg["ff"])
        if not isinstance(cfg.get("context", True), bool):
            raise InputError(f"registration.bpnet.context must be true or false, got {cfg['context']!r}")
        # context: false: no attention between or within the clouds, so each point's embedding
        # sees only its kNN patches (what can transfer between objects)
        self.pointer = self._transformer(emb, heads, ff) if cfg.get("context", True) else None
        if cfg["features"] == "fpfh_dense":
            # residual matching: scores = gain * learned + exp(log_beta) * centred cosine of the
            # input FPFH. gain starts at 0, so the untrained network matches as dense FPFH does
            # and training moves away from that only where it lowers the loss
            self.gain = nn.Parameter(torch.zeros(()))
            self.log_beta = nn.Parameter(torch.tensor(math.log(10.0)))
            self.constant_init = ("gain", "log_beta")  # init_parameters keeps these values

    @staticmethod
    def _transformer(emb: int, heads: int, ff: int):
        """BPNet's cross-attention between the clouds (one encoder and one decoder layer)."""
        enc = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(emb, heads, ff, dropout=0.0, batch_first=True, norm_first=True),
            num_layers=1, norm=nn.LayerNorm(emb), enable_nested_tensor=False)
        return nn.Transformer(d_model=emb, nhead=heads, num_encoder_layers=1, num_decoder_layers=1,
                              dim_feedforward=ff, dropout=0.0, batch_first=True, norm_first=True,
                              custom_encoder=enc)

    def set_naive(self, naive: bool) -> None:
        self.naive = bool(naive)
        self.emb.naive = bool(naive)

    def forward(self, src, tgt, features=None):
        """Log-assignment of src (B, N, 3) to tgt (B, M, 3): (B, N+1, M+1), last row and
        column the dustbins; ``exp`` of a real row sums to ~1.

        ``features`` = (source (B, N, 33), target (B, M, 33)) FPFH of the dense clouds
        (`models.DenseFeatures`), required with ``features: fpfh_dense``, ignored otherwise.
        """
        dense = self.cfg["features"] == "fpfh_dense"
        if self.metric is not None:  # metric_dgcnn: BPNet's network reads, and refines, the metric's output
            features = tuple(self.metric(f.to(src.dtype)) for f in features)
        fs, ft = self.emb(src, tgt, features if dense else None)
        if self.pointer is not None:
            ft_p = self.pointer(fs, ft)  # target queries attend to the source
            fs_p = self.pointer(ft, fs)
            fs = torch.relu(fs + fs_p)
            ft = torch.relu(ft + ft_p)
        scores = fs @ ft.transpose(1, 2) / math.sqrt(fs.shape[-1])
        if dense:
            cos = centred_cosine(features[0].to(scores.dtype), features[1].to(scores.dtype))
            scores = self.gain * scores + self.log_beta.exp() * cos
        return sinkhorn(scores / float(self.cfg["lam"]), self.dustbin, int(self.cfg["sinkhorn_iters"]), self.naive)


#: config keys only BPNet's network (DGCNN, attention) reads: an ``fpfh_metric`` checkpoint may differ in them
#: (and in ``learned``) from the ``metric_dgcnn`` run it starts
DGCNN_KEYS = ("k", "widths", "embedding", "heads", "ff", "context")


def metric_start(have: dict, want: dict) -> bool:
    """Whether a checkpoint of config ``have`` can start a run of config ``want`` as its metric part:
    ``have`` is ``learned: fpfh_metric``, ``want`` is ``learned: metric_dgcnn``, and every other key
    but `DGCNN_KEYS` agrees (the metric's sizes and inputs, the Sinkhorn head, the pose head), so
    the untrained residual (gain 0) gives exactly the checkpoint's matches."""
    if have.get("learned") != "fpfh_metric" or want.get("learned") != "metric_dgcnn":
        return False
    skip = {"learned", *DGCNN_KEYS}
    return all(have.get(k) == want.get(k) for k in set(have) | set(want) if k not in skip)


def metric_state(state: dict) -> dict:
    """The entries of a BPNet state dict that belong to its `FPFHMetric` and the metric's score
    scale (``metric.*``, ``log_beta``, and the constant ``dustbin``)."""
    return {k: v for k, v in state.items() if k.startswith("metric.") or k in ("log_beta", "dustbin")}


def check_head(cfg: dict) -> str:
    """The keys every ``bpnet`` network reads (``features``, ``pose``, ``learned``) checked,
    an `InputError` naming a bad one; returns ``learned``."""
    if cfg["features"] not in FEATURES:
        raise InputError(f"registration.bpnet.features must be one of {', '.join(FEATURES)}, got {cfg['features']!r}")
    if cfg["pose"] not in POSES:
        raise InputError(f"registration.bpnet.pose must be one of {', '.join(POSES)}, got {cfg['pose']!r}")
    learned = cfg.get("learned", "dgcnn")
    if learned not in LEARNED:
        raise InputError(f"registration.bpnet.learned must be one of {', '.join(LEARNED)}, got {learned!r}")
    return learned


def _network_class(learned: str) -> type[nn.Module]:
    """The network class of a learned path: `FPFHMetricNet` for ``fpfh_metric``, else `BPNet`."""
    return FPFHMetricNet if learned == "fpfh_metric" else BPNet


def build(cfg: dict):
    """A fresh ``bpnet`` network from a config dict (see `DEFAULTS`): BPNet's, or for
    ``learned: fpfh_metric`` the FPFH metric (`FPFHMetricNet`). Checkpoints name both
    ``bpnet``; their ``net_config`` picks the class again when they are loaded."""
    cfg = models.net_config("bpnet", cfg)
    return _network_class(check_head(cfg))(cfg)


def loss(model, src, tgt, R, t, generator=None, features=None):
    """NLL of mutual-NN labels; normalised clouds (B,N,3)/(B,M,3), ground truth R (B,3,3), t (B,3)
    (``features``: see `BPNet.forward`)."""
    log_p = model(src, tgt, features)
    with torch.no_grad():
        src_gt = src @ R.transpose(1, 2).to(src) + t[:, None].to(src)
        lab = match_labels(src_gt, tgt, float(model.cfg["match_radius"]))
    value = nll_loss(log_p, lab)
    inliers = float(lab[:, :-1, :-1].sum(dim=(1, 2)).mean())
    return value, {"loss": float(value.detach()), "labels": inliers}


def predict(model, src, tgt, features=None):
    log_p = model(src, tgt, features)
    if model.cfg.get("pose", "svd") == "ransac":
        return pose_ransac(log_p, src, tgt, float(model.cfg["min_confidence"]), float(model.cfg["ransac_distance"]),
                           int(model.cfg["ransac_iterations"]))
    return pose_from_assignment(log_p, src, tgt, float(model.cfg["min_confidence"]))


SPEC = models.register_net(models.NetSpec("bpnet", build, dict(DEFAULTS), loss, predict))


@register_method("bpnet")
def bpnet_method(arg=None, **kw):
    """``get_method("bpnet:RUN_OR_CKPT")``: a trained BPNet as a `Registrar`."""
    return models.load_registrar(arg, expect="bpnet", **kw)
