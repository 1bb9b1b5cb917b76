"""IDAM: Iterative Distance-Aware similarity Matrix convolution (Li, Zhang, Kang, ECCV 2020).

Pipeline (reference sizes in brackets; all from the config):

* Features: a GNN of four edge-convolution layers on a static kNN graph (k [8]) with
  edge features ``x_j - x_i`` and width [64], or FPFH (Open3D, 33-d, no learning);
* a significance head (MLP [64, 32, 1]) scores every point; **hard point elimination**
  keeps the ``keep_ratio`` [1/6] best-scored points of each cloud at test time. During
  training it keeps half positives (source points with a ground-truth neighbour closer
  than ``match_radius`` [0.05]) and half negatives, drawn at random, each paired with
  its ground-truth nearest target point, so the true correspondence is the diagonal;
* ``iterations`` [3] of **distance-aware similarity-matrix convolution**: for every pair
  (i, j) the features ``[f_i, g_j, |p_i - q_j|, (p_i - q_j)/|p_i - q_j|]`` go through a
  shared MLP [64, 64]; a max over j gives per-point features for the weight head
  [32, 1] (**soft elimination**); a second MLP [32, 1] gives the similarity logits
  (clamped to +-20); each source point takes its most similar target point;
* **hybrid elimination**: sigmoid weights, zeroed below their median, normalised;
  weighted SVD (`svd.weighted_procrustes`, not back-propagated, as in the reference),
  and the source is moved by the estimate before the next iteration.
* Losses (training): *mutual supervision* (the significance score regresses the
  negative entropy of the first iteration's similarity rows/columns, detached),
  *matching* (cross-entropy of the true correspondence, on positives), and *soft
  elimination* (binary cross-entropy of the weights against "this match is correct").

Choices: the inputs are Match-Normalised (`models.normalise`), as in the modified IDAM
of Dang et al. 2022 that AutoSynth trains; random choices in training come from an
explicit `torch.Generator`.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import InputError
from ...nn.knn import knn_indices
from ..base import register_method
from ..svd import DegenerateAlignmentWarning, weighted_procrustes
from . import models
from .descriptors import fpfh_features

DEFAULTS: dict[str, Any] = {
    "features": "gnn",  # gnn | fpfh
    "k": 8,
    "embedding": 64,
    "gnn_layers": 4,
    "iterations": 3,
    "keep_ratio": 0.1667,
    "match_radius": 0.05,
    "fpfh_radius": [0.1, 0.2],  # normal, feature radii in the normalised frame
    "icp_refine": False,
    "icp_distance": 0.1,
}


class MLP(nn.Module):
    """Shared pointwise MLP on the last axis: Linear-BN-ReLU blocks, plain Linear last."""

    def __init__(self, chans: list[int]):
        super().__init__()
        self.lins = nn.ModuleList(nn.Linear(a, b, bias=(i == len(chans) - 2)) for i, (a, b) in enumerate(zip(chans[:-1], chans[1:])))
        self.bns = nn.ModuleList(nn.BatchNorm1d(c) for c in chans[1:-1])

    def forward(self, x):
        """x (..., C_in) -> (..., C_out), BatchNorm over every entry but the last axis."""
        shape = x.shape[:-1]
        y = x.reshape(-1, x.shape[-1])
        for lin, bn in zip(self.lins[:-1], self.bns):
            y = torch.relu(bn(lin(y)))
        y = self.lins[-1](y)
        return y.reshape(shape + (y.shape[-1],))

class Propagate(nn.Module):
    """One edge convolution: ``point(max_j edge(x_j - x_i))`` over the k neighbours."""

    def __init__(self, cin: int, emb: int):
        super().__init__()
        self.edge = MLP([cin, emb, emb])
        self.point = nn.Linear(emb, emb)

    def forward(self, x, idx):
        """x (B, N, C_in), idx (B, N, k) neighbour indices -> (B, N, emb)."""
        B = x.shape[0]
        nb = x[torch.arange(B, device=x.device)[:, None, None], idx]  # (B, N, k, C)
        return self.point(self.edge(nb - x[:, :, None]).amax(dim=2))

class GNN(nn.Module):
    """IDAM's feature extractor: ``layers`` edge convolutions on one static kNN graph."""

    def __init__(self, k: int, emb: int, layers: int):
        super().__init__()
        self.k = int(k)
        self.layers = nn.ModuleList(Propagate(3 if i == 0 else emb, emb) for i in range(int(layers)))

    def forward(self, x):
        """x (B, N, 3) -> (B, N, emb) per-point features."""
        idx = knn_indices(x, self.k)
        for layer in self.layers:
            x = layer(x, idx)
        return x

class IDAM(nn.Module):
    """IDAM on Match-Normalised clouds (`models.normalise`); built from a full config
    (`DEFAULTS`, through `build`). See the module docstring for the pipeline."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.cfg = dict(cfg)
        if cfg["features"] == "gnn":
            self.emb = GNN(cfg["k"], int(cfg["embedding"]), cfg["gnn_layers"])
            e = int(cfg["embedding"])
        elif cfg["features"] == "fpfh":
            self.emb = None
            e = 33
        else:
            raise InputError(f"registration.idam.features must be gnn or fpfh, got {cfg['features']!r}")
        it = int(cfg["iterations"])
        if it < 1:
            raise InputError("registration.idam.iterations must be >= 1")
        self.significance = MLP([e, 64, 32, 1])
        self.sim1 = nn.ModuleList(MLP([2 * e + 4, 64, 64]) for _ in range(it))
        self.sim2 = nn.ModuleList(MLP([64, 32, 1]) for _ in range(it))
        self.weight = nn.ModuleList(MLP([64, 32, 1]) for _ in range(it))

    def features(self, x):
        """Per-point features of x (B, N, 3): (B, N, embedding) GNN or (B, N, 33) FPFH."""
        if self.emb is None:
            return fpfh_features(x, self.cfg["fpfh_radius"])
        return self.emb(x)

    def forward(self, src, tgt, R_gt=None, t_gt=None, generator=None):
        """Register src (B, N, 3) onto tgt (B, M, 3).

        Args:
            R_gt, t_gt: ground truth (B, 3, 3), (B, 3) in the normalised frame, training
                mode only (``tgt ~= src @ R_gt^T + t_gt``); in eval mode pass none.
            generator: `torch.Generator` of the training-time point sampling.
        Returns:
            ``(R (B, 3, 3), t (B, 3), loss () tensor (0 in eval mode), stats {name: float},
            confidence (B,))``.
        """
        training = self.training
        if training and (R_gt is None or t_gt is None):
            raise ValueError("IDAM needs the ground truth in training mode")
        B, N, _ = src.shape
        M = tgt.shape[1]
        n_keep = max(3, min(N, M, int(round(float(self.cfg["keep_ratio"]) * N))))
        fs, ft = self.features(src), self.features(tgt)
        ss = self.significance(fs).squeeze(-1)  # (B, N)
        st = self.significance(ft).squeeze(-1)
        bidx = torch.arange(B, device=src.device)[:, None]
        labels = None
        if training:
            si, ti, labels = self._training_points(src, tgt, R_gt, t_gt, n_keep, generator)
        else:
            si = ss.topk(n_keep, dim=1).indices
            ti = st.topk(n_keep, dim=1).indices
        p, q = src[bidx, si], tgt[bidx, ti]  # (B, n, 3)
        fs, ft, ss, st = fs[bidx, si], ft[bidx, ti], ss[bidx, si], st[bidx, ti]
        R = torch.eye(3, dtype=src.dtype, device=src.device).expand(B, 3, 3).contiguous()
        t = torch.zeros(B, 3, dtype=src.dtype, device=src.device)
        loss = src.new_zeros(())
        stats: dict[str, float] = {}
        wl = None
        for i in range(len(self.sim1)):
            p, R, t, loss, wl = self._iteration(i, p, q, fs, ft, ss, st, R, t, loss, stats, labels)
        stats["loss"] = float(loss.detach())
        conf = torch.sigmoid(wl).detach().mean(dim=1)
        return R, t, loss, stats, conf

    def _training_points(self, src, tgt, R_gt, t_gt, n_keep: int, generator):
        """Training-time points: half positives (a true match within ``match_radius``) and half
        negatives, drawn with ``generator``; returns source and target indices (B, n) and the
        positive labels (B, n)."""
        with torch.no_grad():
            src_gt = src @ R_gt.transpose(1, 2) + t_gt[:, None]
            d = torch.cdist(src_gt, tgt)
            min_d, min_idx = d.min(dim=2)
            pos = (min_d < float(self.cfg["match_radius"])).to(src.dtype)
            n_pos = n_keep // 2
            p_pos = (pos + 1e-5).cpu()
            p_neg = (1 - pos + 1e-5).cpu()
            i_pos = torch.multinomial(p_pos, n_pos, replacement=False, generator=generator)
            # negatives: from the points not already taken
            p_neg = p_neg.scatter(1, i_pos, 0.0)
            i_neg = torch.multinomial(p_neg, n_keep - n_pos, replacement=False, generator=generator)
            si = torch.cat([i_pos, i_neg], dim=1).to(src.device)
            ti = torch.gather(min_idx, 1, si)
            labels = torch.gather(pos, 1, si)
        return si, ti, labels

    def _iteration(self, i: int, p, q, fs, ft, ss, st, R, t, loss, stats: dict[str, float], labels):
        """Iteration ``i``: similarities of the current source points ``p`` to ``q``, their
        correspondences and weights, and a weighted Procrustes step moving ``p``. In training
        mode adds the losses of the iteration to ``loss`` (and ``stats``). Returns
        ``(p, R, t, loss, weight logits (B, n))`` after the step."""
        n_keep = p.shape[1]
        eye = torch.arange(n_keep, device=p.device)
        diff = p[:, :, None] - q[:, None]  # (B, n, n, 3)
        dist = diff.norm(dim=-1, keepdim=True)
        feat = torch.cat([fs[:, :, None].expand(-1, -1, n_keep, -1), ft[:, None].expand(-1, n_keep, -1, -1),
                          dist, diff / (dist + 1e-8)], dim=-1)
        h = self.sim1[i](feat)  # (B, n, n, 64)
        wl = self.weight[i](h.amax(dim=2)).squeeze(-1)  # (B, n) logits
        sim = self.sim2[i](h).squeeze(-1).clamp(-20.0, 20.0)  # (B, n, n)
        if self.training:
            if i == 0:
                with torch.no_grad():
                    pr = torch.log_softmax(sim, dim=2)
                    ent_s = (pr.exp() * pr).sum(2)
                    pc = torch.log_softmax(sim, dim=1)
                    ent_t = (pc.exp() * pc).sum(1)
                l_sig = F.mse_loss(ss, ent_s) + F.mse_loss(st, ent_t)
                loss = loss + l_sig
                stats["sig"] = float(l_sig.detach())
            logp = torch.log_softmax(sim, dim=2)[:, eye, eye]  # (B, n)
            l_match = -(logp * labels).sum() / labels.sum().clamp_min(1.0)
            loss = loss + l_match
            stats[f"match{i}"] = float(l_match.detach())
        corr = sim.argmax(dim=2)  # (B, n)
        if self.training:
            l_w = F.binary_cross_entropy_with_logits(wl, (corr == eye[None]).to(wl.dtype))
            loss = loss + l_w
            stats[f"weight{i}"] = float(l_w.detach())
        q_corr = torch.gather(q, 1, corr[..., None].expand(-1, -1, 3))
        w = torch.sigmoid(wl).detach()
        w = w * (w >= w.median(dim=1, keepdim=True).values).to(w.dtype)
        w = w / (w.sum(dim=1, keepdim=True) + 1e-8)
        with torch.no_grad():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DegenerateAlignmentWarning)
                dR, dt = weighted_procrustes(p.detach(), q_corr.detach(), w)
        p = p @ dR.transpose(1, 2) + dt[:, None]
        R = dR @ R
        t = (dR @ t[..., None]).squeeze(-1) + dt
        return p, R, t, loss, wl


def build(cfg: dict):
    """A fresh IDAM from a config dict (see `DEFAULTS`)."""
    return IDAM(models.net_config("idam", cfg))


def loss(model, src, tgt, R, t, generator=None):
    _, _, value, stats, _ = model(src, tgt, R.to(src), t.to(src), generator=generator)
    return value, stats


def predict(model, src, tgt):
    R, t, _, _, conf = model(src, tgt)
    return R, t, conf


SPEC = models.register_net(models.NetSpec("idam", build, dict(DEFAULTS), loss, predict))


@register_method("idam")
def idam_method(arg=None, **kw):
    """``get_method("idam:RUN_OR_CKPT")``: a trained IDAM as a `Registrar`."""
    return models.load_registrar(arg, expect="idam", **kw)
