"""Presets (``smoke``, ``quick``, ``cpu``, ``paper``) and dotted ``--set key.sub=value`` overrides.

A config is a plain nested dict loaded from ``configs/<preset>.yaml``, checked here against
the shipped presets' keys and types; each stage then reads its sections once into typed
settings (a fitness trial: `autosynth.fitness.settings.read_settings`). Overrides may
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


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` without anchors, aliases and merge keys (``&a``, ``*a``, ``<<``:
    a few nested aliases expand to gigabytes, the "billion laughs"), and without a key
    given twice in one mapping (the last value would silently win)."""

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None):
            raise yaml.composer.ComposerError(
                None, None, f"YAML anchors and aliases (&{event.anchor} / *{event.anchor}) are not allowed in "
                "autosynth files: write the value out", event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        seen: set = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                raise yaml.constructor.ConstructorError(None, None, "YAML merge keys (<<) are not allowed",
                                                        key_node.start_mark)
            if isinstance(key_node, yaml.ScalarNode):
                key = (key_node.tag, key_node.value)
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"key {key_node.value!r} is given twice in one mapping (which value is meant?)",
                        key_node.start_mark)
                seen.add(key)
        return super().construct_mapping(node, deep=deep)


def strict_yaml(text: str) -> Any:
    """``yaml.safe_load`` that refuses anchors, aliases, merge keys and repeated keys
    (`_StrictLoader`); every YAML a command reads (presets, search spaces, ``--set``
    values, a run folder's ``config.yaml``) goes through here."""
    loader = _StrictLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


class _NoAliasDumper(yaml.SafeDumper):
    def ignore_aliases(self, data):  # an object met twice is written out twice: `strict_yaml` reads it back
        return True


def dump_yaml(obj: Any) -> str:
    """``yaml.safe_dump(obj, sort_keys=False)`` without anchors and aliases (a config that
    holds one list twice is written out twice), so `strict_yaml` reads every file we write."""
    return yaml.dump(obj, Dumper=_NoAliasDumper, sort_keys=False)


def load_yaml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The mapping in the YAML file ``path``, read by `strict_yaml`; `InputError` naming the
    file (``what``) when it is missing, a folder, unreadable, malformed or not a mapping."""
    data = parse_file(path, what, strict_yaml, (yaml.YAMLError,))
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
    check_keys(cfg, path)
    problems = check_types(cfg)
    if problems:
        raise InputError("wrong value types (the shipped presets' types):\n  " + "\n  ".join(problems[:20]), path)
    cfg.setdefault("preset", preset)
    cfg = apply_overrides(cfg, overrides)
    check_threads(cfg, path)
    return cfg


def check_threads(cfg: dict[str, Any], path: str | Path | None = None) -> None:
    """Refuse ``threads`` above the cores this process may use (`device.available_cores`):
    torch given 100000 threads crashes (a segfault, "failed to map segment") or hangs.
    0 means all of them; every command reads ``threads`` from a config loaded here."""
    from .device import available_cores

    t = cfg.get("threads", 0)
    if t is None or isinstance(t, bool) or not isinstance(t, int):
        return  # check_types / set_dotted name a wrong type
    cores = available_cores()
    if t < 0 or t > cores:
        raise InputError(f"threads={t}: expected 0 (all cores) to {cores}, the cores available to this process")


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


#: sections whose keys are the user's names, not the schema's (``pipeline.render``: dataset -> models)
FREE_FORM = ("pipeline.render",)


@functools.lru_cache(maxsize=4)
def _required_cached(stamp: tuple) -> frozenset[str]:
    found: list[set[str]] = []
    for path, _mtime in stamp:
        try:
            data = strict_yaml(Path(path).read_text())
        except (OSError, yaml.YAMLError):
            continue
        if isinstance(data, dict):
            keys: dict[str, set[str]] = {}
            _collect(data, "", keys)
            found.append({k for k in keys if k and not k.endswith("[]")})
    return frozenset(set.intersection(*found)) if found else frozenset()


def required_keys() -> frozenset[str]:
    """The dotted keys every shipped preset has: a preset file must have them too."""
    d = config_dir()
    files = sorted(d.glob("*.yaml")) if d.is_dir() else []
    return _required_cached(tuple((str(f), f.stat().st_mtime_ns) for f in files))


def _free_form(key: str, sch: dict[str, set[str]]) -> bool:
    """Whether ``key``'s children are the user's names: a `FREE_FORM` section, a section that
    is an empty mapping in the presets (``search.ray_resources.resources: {}``), or a key that
    is null in every preset (its reader checks it)."""
    if key in FREE_FORM:
        return True
    kinds = sch.get(key, set())
    if kinds and kinds <= {"null"}:
        return True
    return "map" in kinds and not any(k.startswith(key + ".") for k in sch)


def check_keys(cfg: dict[str, Any], path: str | Path) -> None:
    """Refuse a preset (file) whose keys are not the shipped presets' keys, as ``--set``
    refuses them: an unknown section or key (a misspelling would be silently ignored), or
    a missing required one (a later ``KeyError``). `InputError` naming the file and key."""
    sch = schema()
    unknown: list[tuple[str, str, list[str]]] = []

    def walk(node: dict, prefix: str) -> None:
        for k, v in node.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if key not in sch:
                valid = sorted(x.rsplit(".", 1)[-1] for x in sch
                               if x and not x.endswith("[]") and x.rpartition(".")[0] == prefix)
                unknown.append((key, prefix or "top level", valid))
            elif isinstance(v, dict) and not _free_form(key, sch):
                walk(v, key)

    walk(cfg, "")
    if unknown:
        key, where, valid = unknown[0]
        more = f" (and {len(unknown) - 1} more: {', '.join(u[0] for u in unknown[1:4])})" if len(unknown) > 1 else ""
        raise InputError(f"unknown key {key!r} at {where}{more}; valid keys there: {', '.join(valid) or '(none)'}",
                         Path(path))
    present: dict[str, set[str]] = {}
    _collect(cfg, "", present)
    absent = required_keys() - set(present) - {"preset"}  # "preset" defaults to the file's name
    missing = sorted(k for k in absent if k.rpartition(".")[0] not in absent)  # a missing section, not its keys
    if missing:
        shown = ", ".join(missing[:16]) + (", ..." if len(missing) > 16 else "")
        raise InputError(f"preset file lacks required key{'s' if len(missing) > 1 else ''} {shown} (every preset "
                         "has them; start from a shipped preset, e.g. configs/quick.yaml)", Path(path))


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
            value = strict_yaml(raw) if raw.strip() != "" else ""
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
