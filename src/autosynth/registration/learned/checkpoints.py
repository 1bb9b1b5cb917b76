"""Checkpoints of the learned networks: write, find, read, and load the network they hold.

Checkpoints are plain ``torch.save`` dicts of tensors, numbers and strings (written
atomically by `autosynth.checkpoint_io.write_checkpoint`, the fitness trials' writer
too), read back with ``weights_only=True``: ``format``, ``version``, ``net``,
``net_config``, ``pair_config``, ``model`` (state dict), ``optimizer``, ``step``,
``best``, ``extra``, ``provenance`` (JSON text); with a weight average
(``registration.train.ema``) ``model`` is the average and ``last.pt`` also holds
``train_model``, the weights being trained.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ...checkpoint_io import read_checkpoint_file, write_checkpoint
from ...errors import InputError
from ...io import dumps_json, provenance
from .registry import get_net, net_config

CHECKPOINT_FORMAT = "autosynth-registration-checkpoint"
CHECKPOINT_VERSION = 1
#: file names inside a training run folder
BEST, LAST = "best.pt", "last.pt"


def _cpu_state(module) -> dict:
    """A module's state dict as detached CPU tensors (what a checkpoint stores)."""
    return {k: v.detach().cpu() for k, v in module.state_dict().items()}


def save_checkpoint(path: str | os.PathLike, *, net: str, net_cfg: dict, pair_cfg: dict, model, optimizer=None,
                    step: int = 0, best: dict | None = None, extra: dict | None = None, train_model=None) -> Path:
    """Atomically write a checkpoint (see module docstring; through `autosynth.checkpoint_io`).

    ``train_model``: the weights being trained when ``model`` is their moving average
    (``registration.train.ema``), stored as ``train_model`` so that ``--resume`` continues them."""
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "net": net,
        "net_config": json.loads(dumps_json(net_cfg)),
        "pair_config": json.loads(dumps_json(pair_cfg)),
        "model": _cpu_state(model),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "step": int(step),
        "best": json.loads(dumps_json(best or {})),
        "extra": json.loads(dumps_json(extra or {})),
        "provenance": dumps_json(provenance(kind="registration_checkpoint", net=net)),
    }
    if train_model is not None:
        ckpt["train_model"] = _cpu_state(train_model)
    return write_checkpoint(path, ckpt)


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint file, or a training run folder (its ``best.pt``, else ``last.pt``)."""
    p = Path(path)
    if p.is_dir():
        for name in (BEST, LAST):
            if (p / name).is_file():
                return p / name
        raise InputError(f"training run folder has no {BEST} or {LAST}", p)
    if not p.is_file():
        raise InputError("checkpoint not found", p)
    return p


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load (`autosynth.checkpoint_io.read_checkpoint_file`: ``weights_only=True``, a file
    holding code refused) and validate a checkpoint; `InputError` if bad."""
    p = resolve_checkpoint(path)
    ckpt = read_checkpoint_file(p, "checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"not an autosynth registration checkpoint (missing format tag {CHECKPOINT_FORMAT!r})", p)
    if int(ckpt.get("version", -1)) > CHECKPOINT_VERSION:
        raise InputError(f"checkpoint version {ckpt.get('version')} is newer than this autosynth ({CHECKPOINT_VERSION})", p)
    for k in ("net", "net_config", "pair_config", "model"):
        if k not in ckpt:
            raise InputError(f"checkpoint lacks {k!r}", p)
    ckpt["path"] = str(p)
    return ckpt


def load_network(path: str | os.PathLike, expect: str | None = None, device: str = "cpu"):
    """(spec, model in eval mode, checkpoint dict) from a checkpoint or run folder.

    ``expect`` names the network type the caller wants; a checkpoint of another type is
    an `InputError` saying which type it holds.
    """
    ckpt = read_checkpoint(path)
    name = ckpt["net"]
    if expect is not None and name != expect:
        raise InputError(f"checkpoint holds a {name!r} network, not {expect!r} (use --method {name}:... or the right file)", ckpt["path"])
    spec = get_net(name)
    cfg = net_config(name, ckpt["net_config"])
    model = spec.build(cfg)
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except RuntimeError as e:
        raise InputError(f"checkpoint weights do not fit a {name} network with its stored config: {str(e).splitlines()[0][:200]}", ckpt["path"]) from None
    model.to(device).eval()
    return spec, model, ckpt
