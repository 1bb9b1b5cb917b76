"""The registry of learned registration networks: `NetSpec`, `register_net`, `get_net`.

A network is described by a `NetSpec` (how to build it from its config section, its
training loss, its pose prediction) registered under a name (``bpnet``, ``idam``;
users may register their own with `register_net`). The built-in networks register
themselves when their module is imported; `get_net` imports it on first use.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any

from ...errors import InputError


@dataclasses.dataclass(frozen=True)
class NetSpec:
    """How the training loop and the Registrar drive one network type.

    Attributes:
        name: registry name.
        build: ``(net_config: dict) -> torch.nn.Module``.
        defaults: default ``net_config`` (keys a preset may override).
        loss: ``(model, src, tgt, R, t, generator) -> (loss, stats: dict[str, float])`` on
            normalised (B,N,3)/(B,M,3) clouds and the ground-truth pose in that frame
            (``tgt ~= src @ R^T + t``), model in train mode.
        predict: ``(model, src, tgt) -> (R (B,3,3), t (B,3), confidence (B,))`` in the
            normalised frame, model in eval mode, no gradients needed.
    """

    name: str
    build: Callable[[dict], Any]
    defaults: dict
    loss: Callable[..., Any]
    predict: Callable[..., Any]


_NETS: dict[str, NetSpec] = {}
#: the built-in networks' modules, imported by name on first use (they import this registry)
_NET_MODULES = {"bpnet": "autosynth.registration.learned.bpnet", "idam": "autosynth.registration.learned.idam"}


def register_net(spec: NetSpec) -> NetSpec:
    _NETS[spec.name] = spec
    return spec


def get_net(name: str) -> NetSpec:
    if name not in _NETS and name in _NET_MODULES:
        importlib.import_module(_NET_MODULES[name])
    if name not in _NETS:
        raise InputError(f"unknown registration network {name!r}; valid: {', '.join(sorted(set(_NETS) | set(_NET_MODULES)))}")
    return _NETS[name]


def net_config(name: str, section: dict | None) -> dict:
    """The network's defaults updated with ``section`` (unknown keys are an error)."""
    spec = get_net(name)
    cfg = dict(spec.defaults)
    for k, v in (section or {}).items():
        if k not in cfg:
            raise InputError(f"registration.{name}: unknown key {k!r}; valid: {', '.join(sorted(cfg))}")
        cfg[k] = v
    return cfg
