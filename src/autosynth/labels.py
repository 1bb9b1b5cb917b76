"""Readable names of what ran: fitness definitions, learned networks, and the IDAM caveat.

Reports, tables and plots name every learned row by the network that produced it, read from
the run's own checkpoint (`autosynth.registration.learned.describe.describe_run`), never from
the preset of the command that evaluates it: ``bpnet`` run folders hold whichever learned path
their preset trained. No torch here: these are plain functions over config dicts.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: ``fitness.score`` -> what the search's fitness measures
FITNESS_LABELS = {
    "target": "D_tgt Chamfer x1e3, the paper's",
    "relative": "D_tgt Chamfer / held-out Chamfer of the policy's own shapes",
    "holdout": "held-out Chamfer alone, a target-free control",
    "registration": "eq. 1: the preset's registration network briefly trained on D_syn(P), "
                    "scored by registering the target object",
}


def fitness_score(config: Mapping[str, Any] | None) -> str:
    """``fitness.score`` of a config (``target``, the paper's, when absent)."""
    return str(((config or {}).get("fitness") or {}).get("score") or "target")


#: ``fitness.score`` -> the unit of a fitness value, for tables and messages (Chamfer x10^3 for ``target``)
FITNESS_UNITS = {
    "relative": "D_tgt / held-out Chamfer",
    "holdout": "held-out Chamfer x10^3 (target-free control)",
    "registration": "target views' mean rotation error / max_error_deg (eq. 1)",
}


def fitness_unit(config: Mapping[str, Any] | None) -> str:
    """What a fitness value under ``config`` measures (``fitness.score``): D_tgt's Chamfer
    x 10^3, its ratio to the held-out shapes' Chamfer, ..."""
    return FITNESS_UNITS.get(fitness_score(config), "Chamfer x10^3")


def fitness_label(score: str | None) -> str:
    """A readable definition of a ``fitness.score`` value, ``"LABEL (fitness.score: VALUE)"``;
    an unknown value is returned as it is (a score added later still gets a name)."""
    if score is None:
        return "unknown"
    text = FITNESS_LABELS.get(str(score))
    return f"{text} (fitness.score: {score})" if text else str(score)


#: BPNet's ``learned`` paths -> (short name for tables, what it is)
BPNET_PATHS = {
    "dgcnn": ("BPNet", "BPNet's network: Match-Normalised DGCNN{attention} into the Sinkhorn head"),
    "fpfh_metric": ("FPFH-metric", "a residual MLP on each point's dense FPFH into BPNet's Sinkhorn head, "
                                   "no DGCNN, no attention"),
    "metric_dgcnn": ("FPFH-metric+BPNet", "BPNet's network{attention} on the FPFH metric's output, its score "
                                          "added to the metric's with a gain starting at 0, into the Sinkhorn head"),
}
#: IDAM's ``features`` -> short name
IDAM_FEATURES = {"gnn": "IDAM", "fpfh": "IDAM(FPFH)"}


def network_name(net: str, net_cfg: Mapping[str, Any] | None) -> str:
    """Short name of a trained network for tables: ``BPNet`` only for BPNet's own network
    (``learned: dgcnn``), ``FPFH-metric`` for ``learned: fpfh_metric``, ``FPFH-metric+BPNet``
    for ``learned: metric_dgcnn``; ``IDAM`` (``features: gnn``) or ``IDAM(FPFH)``; another
    registered network by its name."""
    cfg = dict(net_cfg or {})
    if net == "bpnet":
        learned = str(cfg.get("learned", "dgcnn"))
        return BPNET_PATHS[learned][0] if learned in BPNET_PATHS else f"BPNet({learned})"
    if net == "idam":
        feats = str(cfg.get("features", "gnn"))
        return IDAM_FEATURES.get(feats, f"IDAM({feats})")
    return net


def network_path(net: str, net_cfg: Mapping[str, Any] | None, pair_cfg: Mapping[str, Any] | None = None) -> str:
    """One line saying what the learned path is (inputs, layers, pose head)."""
    cfg = dict(net_cfg or {})
    pose = {"ransac": "RANSAC", "svd": "SVD"}.get(str(cfg.get("pose", "svd")), str(cfg.get("pose")))
    icp = " + ICP" if cfg.get("icp_refine") else ""
    if net == "bpnet":
        learned = str(cfg.get("learned", "dgcnn"))
        att = "" if cfg.get("context", True) is False else " + attention"
        text = BPNET_PATHS.get(learned, (None, f"BPNet learned: {learned}"))[1].format(attention=att)
        feats = str(cfg.get("features", "xyz"))
        inputs = {"xyz": "coordinates", "fpfh": "FPFH of the network's points", "fpfh_dense": "dense FPFH"}.get(feats, feats)
        scales = cfg.get("fpfh_scales") or [1.0]
        if feats == "fpfh_dense" and len(scales) > 1:
            inputs += f" at {len(scales)} scales"
        return f"bpnet, learned: {learned} ({text}; inputs: {inputs}; pose: {pose}{icp})"
    if net == "idam":
        feats = str(cfg.get("features", "gnn"))
        what = "GNN features" if feats == "gnn" else "FPFH features, not learned"
        return f"idam, features: {feats} ({what}, similarity-matrix convolution, {cfg.get('iterations', '?')} iterations; pose: SVD{icp})"
    return net


#: the paper's IDAM-AutoSynth rows (autosynth.tex): dataset -> (table, R@5deg, AR)
PAPER_IDAM = {"tudl": ("TUD-L, Table 1", 0.40, 0.474), "lm": ("LM, Table 2", 0.21, 0.392),
              "lmo": ("LM-O, Table 3", 0.14, 0.303)}


def idam_caveat(dataset: str | None = None) -> str:
    """The note beside IDAM rows: IDAM is a local method, and the paper's IDAM-AutoSynth numbers
    (of ``dataset`` when the paper has it, else TUD-L and LM-O)."""
    rows = [PAPER_IDAM[dataset]] if dataset in PAPER_IDAM else [PAPER_IDAM["tudl"], PAPER_IDAM["lmo"]]
    paper = "; ".join(f"R@5deg {r:.2f}, AR {ar:.3f} on {t}" for t, r, ar in rows)
    return ("IDAM is a local method: trained on full SO(3) poses it cannot register arbitrary BOP poses, "
            "and trained within 45 deg it converges only from starts within about 45 deg of the true pose "
            "(docs/results.md, \"IDAM's convergence basin on BOP poses\"). Read its rows as that, not as the "
            f"paper's IDAM-AutoSynth ({paper}).")
