"""Presets (``smoke``, ``quick``, ``paper``) and dotted ``--set key.sub=value`` overrides.

A config is a plain nested dict loaded from ``configs/<preset>.yaml``. Overrides may
only change keys that exist in the preset (a typo is an error that lists the valid
keys at that level); values are parsed as YAML scalars (``3``, ``1e-3``, ``true``,
``[64,128]``, ``null``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from pathlib import Path
from typing import Any, Iterable

import yaml

from .errors import InputError
from .paths import config_dir

PRESETS = ("smoke", "quick", "cpu", "paper")

#: decimal literals YAML 1.1 leaves as strings (1e-3, 5E+2); not nan/inf, which stay words
_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def available_presets() -> list[str]:
    d = config_dir()
    found = sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []
    return found or list(PRESETS)


def load_yaml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found", p)
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"malformed {what}: {e}", p) from None
    if not isinstance(data, dict):
        raise InputError(f"{what} must hold a mapping at top level, found {type(data).__name__}", p)
    return data


def load_preset(preset: str = "quick", overrides: Iterable[str] = ()) -> dict[str, Any]:
    """Load a preset by name (or a path to a YAML file) and apply ``key=value`` overrides."""
    if preset.endswith((".yaml", ".yml")) or "/" in preset:
        cfg = load_yaml(preset, "preset file")
    else:
        path = config_dir() / f"{preset}.yaml"
        if not path.exists():
            raise InputError(
                f"unknown preset {preset!r}; valid presets: {', '.join(available_presets())}"
            )
        cfg = load_yaml(path, "preset file")
    cfg.setdefault("preset", preset)
    return apply_overrides(cfg, overrides)


def apply_overrides(cfg: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    out = copy.deepcopy(cfg)
    for item in overrides or ():
        if "=" not in item:
            raise InputError(f"--set expects key.sub=value, got {item!r}")
        key, _, raw = item.partition("=")
        key = key.strip()
        try:
            value = yaml.safe_load(raw) if raw.strip() != "" else ""
        except yaml.YAMLError:
            value = raw
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):  # YAML 1.1 reads "1e-3" as a string
            value = float(value)
        set_dotted(out, key, value)
    return out


def set_dotted(cfg: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node: Any = cfg
    for i, part in enumerate(parts):
        if not isinstance(node, dict):
            raise InputError(f"--set {key}: {'.'.join(parts[:i])} is not a section")
        if part not in node:
            valid = ", ".join(sorted(node)) or "(none)"
            where = ".".join(parts[:i]) or "top level"
            raise InputError(f"--set {key}: unknown key {part!r} at {where}; valid keys: {valid}")
        if i == len(parts) - 1:
            old = node[part]
            if isinstance(old, dict) and not isinstance(value, dict):
                raise InputError(f"--set {key}: {key} is a section, give one of its keys")
            node[part] = value
        else:
            node = node[part]


def get_dotted(cfg: dict[str, Any], key: str, default: Any = None) -> Any:
    node: Any = cfg
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def config_hash(cfg: dict[str, Any]) -> str:
    """Stable short hash of a config (for caches and resume checks)."""
    text = json.dumps(cfg, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def diff_configs(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Human-readable differences ``key: old -> new`` between two nested dicts."""
    lines: list[str] = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        if k not in a:
            lines.append(f"{key}: (absent) -> {b[k]!r}")
        elif k not in b:
            lines.append(f"{key}: {a[k]!r} -> (absent)")
        elif isinstance(a[k], dict) and isinstance(b[k], dict):
            lines.extend(diff_configs(a[k], b[k], key + "."))
        elif a[k] != b[k]:
            lines.append(f"{key}: {a[k]!r} -> {b[k]!r}")
    return lines
