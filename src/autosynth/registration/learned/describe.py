"""What a trained network is, read from its own checkpoint: the names reports give it.

`describe_run(path)` answers for a checkpoint file or a training run folder with the
network's learned path (``learned``/``features`` of its stored config), its parameter count,
and the preset and fitness definition of the command that trained it (the run folder's
``config.yaml``, or the checkpoint's ``extra``): what actually ran, whatever preset the
evaluating command uses.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ...errors import InputError
from ...labels import fitness_label, network_name, network_path
from .checkpoints import read_checkpoint, resolve_checkpoint
from .registry import get_net, net_config

#: method names whose argument is a checkpoint of a learned network (``NAME:RUN``)
LEARNED_METHODS = ("bpnet", "idam")


def parameter_count(net: str, net_cfg: dict) -> int:
    """Trainable parameters of network ``net`` built from ``net_cfg`` (buffers not counted)."""
    model = get_net(net).build(net_config(net, net_cfg))
    return int(sum(p.numel() for p in model.parameters()))


def _run_config(ckpt_path: Path) -> dict:
    """The full config of the training run holding ``ckpt_path`` (its ``config.yaml``), or {}."""
    import yaml

    cfg_file = ckpt_path.parent / "config.yaml"
    if not cfg_file.is_file():
        return {}
    try:
        cfg = yaml.safe_load(cfg_file.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return {}
    return cfg if isinstance(cfg, dict) else {}


def describe_checkpoint(ckpt: dict) -> dict[str, Any]:
    """`describe_run` of an already read checkpoint dict (`read_checkpoint`)."""
    net = str(ckpt["net"])
    ncfg = net_config(net, ckpt["net_config"])
    path = Path(ckpt.get("path", "."))
    extra = ckpt.get("extra") or {}
    run_cfg = _run_config(path)
    preset = extra.get("preset", run_cfg.get("preset"))
    score = extra.get("fitness_score")
    if score is None and run_cfg:
        score = (run_cfg.get("fitness") or {}).get("score") or "target"
    try:
        prov = json.loads(ckpt.get("provenance") or "{}")
    except (TypeError, ValueError):
        prov = {}
    prov = prov if isinstance(prov, dict) else {}
    out = {
        "name": network_name(net, ncfg),
        "net": net,
        "path": network_path(net, ncfg),
        "parameters": parameter_count(net, ncfg),
        "preset": preset,
        "fitness": score,
        "fitness_label": fitness_label(score) if score is not None else None,
        "steps": int(ckpt.get("step", 0)),
        "max_rotation_deg": (ckpt.get("pair_config") or {}).get("max_rotation_deg"),
        # the code that wrote the checkpoint (a checkpoint from before code_version: its package version)
        "code_version": prov.get("code_version") or prov.get("autosynth_version"),
    }
    for key in ("learned", "features", "context", "fpfh_scales", "metric_hidden"):
        if key in ncfg:
            out[key] = ncfg[key]
    if extra.get("init"):
        out["init"] = {k: extra["init"].get(k) for k in ("checkpoint", "net", "step", "learned") if k in extra["init"]}
    return out


def describe_run(path: str | os.PathLike) -> dict[str, Any]:
    """The network of a checkpoint file or training run folder (its ``best.pt``, else ``last.pt``):

    ``name`` (its short name in tables: `autosynth.labels.network_name`), ``net``, ``path``
    (one line: learned path, inputs, pose head), ``learned`` / ``features`` / ``context`` /
    ``fpfh_scales`` / ``metric_hidden`` (those of its config it has), ``parameters``
    (trainable), ``preset`` and ``fitness`` (``fitness.score``) of the command that trained it
    with ``fitness_label`` (None when the checkpoint does not say), ``steps``,
    ``max_rotation_deg`` (training poses), ``code_version`` (of the code that wrote the
    checkpoint), ``init`` (the checkpoint it started from, if any).
    `InputError` when it is not a readable checkpoint.
    """
    return describe_checkpoint(read_checkpoint(resolve_checkpoint(path)))


def describe_spec(spec: str) -> dict[str, Any] | None:
    """`describe_run` of a method spec ``bpnet:RUN`` / ``idam:RUN``; None for any other method
    (a classical one, a results CSV, a learned spec without a checkpoint)."""
    name, _, arg = spec.partition(":")
    if name not in LEARNED_METHODS or not arg:
        return None
    try:
        return describe_run(arg)
    except InputError:
        return None  # the method itself reports the bad checkpoint when it is built
