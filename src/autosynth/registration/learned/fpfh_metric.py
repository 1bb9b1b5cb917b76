"""The FPFH metric (``registration.bpnet.learned: fpfh_metric``, "FPFH-metric"): a learned
per-point metric on the dense FPFH, matched by BPNet's Sinkhorn head, as its own network.

No DGCNN, no Match Normalization, no attention: `FPFHMetric` (a residual MLP, about 6k
parameters at the ``quick`` / ``cpu`` sizes) maps each point's dense FPFH (one or more
scales) to 33 bins, whose centred cosine times a learned scale ``exp(log_beta)`` goes into
the dustbin Sinkhorn (`autosynth.nn.assignment`); the pose is BPNet's pose head
(`autosynth.registration.learned.poses`). `FPFHMetricNet` reads only the config keys it
uses (``features`` must be ``fpfh_dense``, ``fpfh_scales``, ``metric_hidden``, ``lam``,
``dustbin``, ``sinkhorn_iters``); BPNet's DGCNN and attention keys do not apply to it.

It is trained and saved as a ``bpnet`` network (`autosynth.registration.learned.bpnet.build`
picks this class for ``learned: fpfh_metric``), so its checkpoints, ``evaluate --method
bpnet:RUN`` and its state-dict keys (``metric.*``, ``log_beta``, ``dustbin``) are those of
the BPNet path it used to be. ``learned: metric_dgcnn`` puts an `FPFHMetric` in front of
BPNet's network, and can start from this network's weights (`bpnet.metric_state`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ...errors import InputError
from ...nn.assignment import centred_cosine, sinkhorn
from .descriptors import check_scales


class FPFHMetric(nn.Module):
    """A learned metric on the input FPFH: ``m(a) = a_0 + W2 relu(W1 a + b1)``, W2 starting at
    0 (so the untrained metric returns the base histogram ``a_0`` and the network matches as
    dense FPFH does).

    ``a`` is one point's histograms at ``scales`` radii (``fpfh_scales``: 33 bins each, the
    base one first); the output has the base histogram's 33 bins. It sees those and nothing
    else: no coordinates, no other point of either cloud, so what it learns (which bins to
    trust, which to merge, how much the wider neighbourhood's shape should count) cannot
    encode which object it is looking at.
    """

    def __init__(self, dim: int, hidden: int, scales: int = 1):
        super().__init__()
        self.dim = int(dim)
        self.inner = nn.Linear(self.dim * int(scales), int(hidden))
        self.outer = nn.Parameter(torch.zeros(self.dim, int(hidden)))
        self.constant_init = ("outer",)  # init_parameters keeps the zero residual

    def forward(self, a):
        return a[..., :self.dim] + torch.relu(self.inner(a)) @ self.outer.T


class FPFHMetricNet(nn.Module):
    """``learned: fpfh_metric``: an `FPFHMetric` on both clouds' dense FPFH, scores
    ``exp(log_beta) * centred_cosine`` (``log_beta`` starts at log 10), then the dustbin
    Sinkhorn. Built from a full ``registration.bpnet`` config (through `bpnet.build`)."""

    def __init__(self, cfg: dict):
        super().__init__()
        learned = cfg.get("learned", "fpfh_metric")
        if cfg["features"] != "fpfh_dense":
            raise InputError(f"registration.bpnet.learned: {learned} learns a metric on the dense FPFH and needs "
                             f"features: fpfh_dense, got features: {cfg['features']}")
        scales = check_scales(cfg.get("fpfh_scales", [1.0]))
        self.cfg = dict(cfg)
        self.register_buffer("dustbin", torch.tensor(float(cfg["dustbin"])))
        self.naive = False
        self.metric = FPFHMetric(33, int(cfg.get("metric_hidden", 64)), len(scales))
        self.log_beta = nn.Parameter(torch.tensor(math.log(10.0)))
        self.constant_init = ("log_beta",)  # init_parameters keeps this value

    def set_naive(self, naive: bool) -> None:
        """``naive = True``: the log-domain Sinkhorn (the reference) instead of the scaled one."""
        self.naive = bool(naive)

    def forward(self, src, tgt, features=None):
        """Log-assignment (B, N+1, M+1) of src (B, N, 3) to tgt (B, M, 3) from ``features`` =
        (source (B, N, 33 * scales), target (B, M, 33 * scales)) dense FPFH
        (`descriptors.DenseFeatures`); the coordinates set only the dtype."""
        if features is None:
            raise InputError("learned: fpfh_metric needs the dense FPFH of both clouds (features: fpfh_dense); none were given")
        fa, fb = (self.metric(f.to(src.dtype)) for f in features)
        scores = self.log_beta.exp() * centred_cosine(fa, fb)
        return sinkhorn(scores / float(self.cfg["lam"]), self.dustbin, int(self.cfg["sinkhorn_iters"]), self.naive)
