"""Build step that ships the presets inside the package.

The presets are edited in ``configs/`` at the repository root. A wheel (or a
non-editable ``pip install .``) has no repository root, so ``build_py`` copies every
``configs/*.yaml`` into ``autosynth/presets/`` of the built package, where
`autosynth.paths.config_dir` finds them through ``importlib.resources``. An editable
install copies nothing: it reads ``configs/`` of the checkout directly, so a new
preset file is picked up with no build. Everything else is in ``pyproject.toml``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py as _build_py

HERE = Path(__file__).resolve().parent


class build_py(_build_py):
    """``build_py`` plus ``configs/*.yaml`` -> ``autosynth/presets/``."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        presets = sorted((HERE / "configs").glob("*.yaml"))
        if not presets:
            raise SystemExit(f"no presets found in {HERE / 'configs'}; cannot build a package without them")
        dest = Path(self.build_lib) / "autosynth" / "presets"
        dest.mkdir(parents=True, exist_ok=True)
        for f in presets:
            shutil.copyfile(f, dest / f.name)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        out = super().get_outputs(include_bytecode)
        dest = Path(self.build_lib) / "autosynth" / "presets"
        return out + [str(dest / f.name) for f in sorted((HERE / "configs").glob("*.yaml"))]


setup(cmdclass={"build_py": build_py})
