"""Where things live: the presets, the repository root and the shared real data.

Presets: ``configs/*.yaml`` of the checkout is where they are edited. An installed
package (a wheel, ``pip install .``) carries a copy in ``autosynth/presets/`` (the
build copies every ``configs/*.yaml``, see ``setup.py``), read through
``importlib.resources``; an editable install or a source checkout on ``PYTHONPATH``
has no such copy and reads ``configs/`` itself, so a new preset file needs no rebuild.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from .errors import InputError

#: repository root when running from a checkout (src/autosynth/paths.py -> ../..)
REPO_ROOT = Path(__file__).resolve().parents[2]

#: the prefix of preset paths that live in the shared data folder
DATA_PREFIX = "data:"


def in_checkout() -> bool:
    """Whether this package runs from a source checkout (editable install or PYTHONPATH)."""
    return (REPO_ROOT / "pyproject.toml").is_file() and (REPO_ROOT / "src" / "autosynth").is_dir()


def packaged_config_dir() -> Path | None:
    """``autosynth/presets/`` of an installed package, or None (a checkout has none)."""
    try:
        res = resources.files("autosynth") / "presets"
    except (ModuleNotFoundError, TypeError):  # pragma: no cover - not imported as a package
        return None
    path = Path(str(res))
    return path if path.is_dir() and any(path.glob("*.yaml")) else None


def config_dir() -> Path:
    """Folder holding the preset YAML files.

    ``$AUTOSYNTH_CONFIG_DIR`` if set, else the presets shipped in the installed package,
    else ``configs/`` of the checkout.
    """
    env = os.environ.get("AUTOSYNTH_CONFIG_DIR")
    if env:
        return Path(env)
    return packaged_config_dir() or REPO_ROOT / "configs"


def shared_data_dir() -> Path:
    """Folder of the real data shipped beside the checkout (``$AUTOSYNTH_DATA`` overrides).

    Defaults to ``<repo>/../shared/data``; tests and demos read real objects from it.
    """
    env = os.environ.get("AUTOSYNTH_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def resolve_data_path(p: str | os.PathLike) -> Path:
    """Resolve a path from a preset: ``data:REL`` means relative to :func:`shared_data_dir`."""
    s = str(p)
    if s.startswith(DATA_PREFIX):
        return shared_data_dir() / s[len(DATA_PREFIX):]
    return Path(s).expanduser()


def require_data_path(p: str | os.PathLike, what: str, instead: str) -> Path:
    """`resolve_data_path`, raising `InputError` when the path does not exist.

    For a preset default in the shared data folder (``data:...``) the message says that
    folder is missing (as it is outside a checkout) and what to pass ``instead``
    (e.g. ``--target MESH``), not only "not found".
    """
    path = resolve_data_path(p)
    if path.exists():
        return path
    s = str(p)
    if s.startswith(DATA_PREFIX):
        data = shared_data_dir()
        where = (f"the shared data folder {data} does not exist" if not data.is_dir()
                 else f"it is not in the shared data folder {data}")
        hint = "" if in_checkout() else " (this is an installed copy: the preset defaults point into a checkout's data)"
        raise InputError(f"{what} {s!r} not found: {where}{hint}; pass {instead}, "
                         f"or set AUTOSYNTH_DATA to a folder holding {s[len(DATA_PREFIX):]}", path)
    raise InputError(f"{what} not found", path)
