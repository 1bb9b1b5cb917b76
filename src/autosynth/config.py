"""Presets (``smoke``, ``quick``, ``paper``) and dotted ``--set key.sub=value`` overrides.

A config is a plain nested dict loaded from ``configs/<preset>.yaml``. Overrides may
only change keys that exist in the preset (a typo is an error that lists the valid
keys at that level); values are parsed as YAML scalars (``3``, ``1e-3``, ``true``,
``[64,128]``, ``null``).

Types: the shipped presets are the schema. A key that holds an integer in every preset
takes only integers (``3.5`` and ``true`` are refused: a bool is an int in Python), a
float key takes any number but not a bool, a bool key only ``true``/``false``, a string
key only strings, a list key only lists (whose items follow the presets' items); a key
that is null in every preset takes anything (its reader checks it). The same check runs
on a preset file given by path, so a hand-edited YAML is held to the same types.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError
from .io import parse_file
from .paths import config_dir

PRESETS = ("smoke", "quick", "cpu", "paper")

#: decimal literals YAML 1.1 leaves as strings (1e-3, 5E+2); not nan/inf, which stay words
_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def available_presets() -> list[str]:
    d = config_dir()
    found = sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []
    return found or list(PRESETS)


def load_yaml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The mapping in the YAML file ``path``; `InputError` naming the file (``what``) when it
    is missing, a folder, unreadable, malformed or not a mapping."""
    data = parse_file(path, what, yaml.safe_load, (yaml.YAMLError,))
    if not isinstance(data, dict):
        raise InputError(f"{what} must hold a mapping at top level, found {type(data).__name__}", Path(path))
    return data


def load_preset(preset: str = "quick", overrides: Iterable[str] = ()) -> dict[str, Any]:
    """Load a preset by name (or a path to a YAML file) and apply ``key=value`` overrides."""
    if preset.endswith((".yaml", ".yml")) or "/" in preset:
        path = Path(preset)
        cfg = load_yaml(path, "preset file")
    else:
        path = config_dir() / f"{preset}.yaml"
        if not path.exists():
            raise InputError(
                f"unknown preset {preset!r}; valid presets: {', '.join(available_presets())}"
            )
        cfg = load_yaml(path, "preset file")
    problems = check_types(cfg)
    if problems:
        raise InputError("wrong value types (the shipped presets' types):\n  " + "\n  ".join(problems[:20]), path)
    cfg.setdefault("preset", preset)
    return apply_overrides(cfg, overrides)


# ---- types: the shipped presets are the schema ---------------------------------------------

def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):  # before int: True is an int in Python
        return "bool"
    if isinstance(v, int):
        return "int"
    if isinstance(v, float):
        return "float"
    if isinstance(v, str):
        return "str"
    if isinstance(v, list):
        return "list"
    if isinstance(v, dict):
        return "map"
    return type(v).__name__


_GOT_WORDS = {"int": "an integer", "float": "a float", "bool": "a bool", "str": "a string", "list": "a list",
              "map": "a mapping", "null": "null"}
_KIND_WORDS = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
               "list": "a list", "map": "a section (mapping)", "null": "null"}


def _collect(node: Any, prefix: str, out: dict[str, set[str]]) -> None:
    out.setdefault(prefix, set()).add(_kind(node))
    if isinstance(node, dict):
        for k, v in node.items():
            _collect(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(node, list):
        for v in node:
            if not isinstance(v, (dict, list)):
                out.setdefault(prefix + "[]", set()).add(_kind(v))


@functools.lru_cache(maxsize=4)
def _schema_cached(stamp: tuple) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for path, _mtime in stamp:
        try:
            data = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError):
            continue
        if isinstance(data, dict):
            _collect(data, "", out)
    return out


def schema() -> dict[str, set[str]]:
    """Dotted key -> the value kinds it has in the shipped presets (``key[]``: list items)."""
    d = config_dir()
    files = sorted(d.glob("*.yaml")) if d.is_dir() else []
    return _schema_cached(tuple((str(f), f.stat().st_mtime_ns) for f in files))


def _accepts(kinds: set[str], value: Any) -> bool:
    k = _kind(value)
    if not kinds or kinds <= {"null"}:  # untyped (null in every preset): its reader checks it
        return True
    if k in kinds:
        return True
    return k == "int" and "float" in kinds  # an integer is a fine float


def _expected(kinds: set[str]) -> str:
    words = [_KIND_WORDS.get(k, k) for k in sorted(kinds - {"null"}, key=lambda k: (k != "int", k))]
    if "int" in kinds and "float" in kinds:
        words = [_KIND_WORDS["float"]] + [w for w in words if w not in (_KIND_WORDS["int"], _KIND_WORDS["float"])]
    text = " or ".join(words)
    return text + (" or null" if "null" in kinds else "")


def _problems(key: str, value: Any, sch: dict[str, set[str]]) -> Iterable[str]:
    kinds = sch.get(key, set())
    if key and not _accepts(kinds, value):
        shown = repr(value) if isinstance(value, str) else _shown(value)
        yield f"{key}: expected {_expected(kinds)}, got {shown} ({_GOT_WORDS.get(_kind(value), _kind(value))})"
        return
    if isinstance(value, list):
        items = sch.get(key + "[]", set())
        bad = [v for v in value if not isinstance(v, (dict, list)) and not _accepts(items, v)]
        if bad:
            yield f"{key}: list items must be {_expected(items)}, got {bad[0]!r}"
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _problems(f"{key}.{k}" if key else str(k), v, sch)


def type_problem(key: str, value: Any) -> str | None:
    """Why ``value`` does not fit ``key``'s type in the presets, or None when it does."""
    return next(iter(_problems(key, value, schema())), None)


def check_types(cfg: dict[str, Any]) -> list[str]:
    """Every key of ``cfg`` whose value does not fit the presets' type (one line each)."""
    return list(_problems("", cfg, schema()))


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
            problem = type_problem(key, value)
            if problem:
                raise InputError(f"--set {key}={_shown(value)}: {problem.split(': ', 1)[1]}")
            node[part] = value
        else:
            node = node[part]


def _shown(v: Any) -> str:
    return "true" if v is True else "false" if v is False else "null" if v is None else str(v)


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
