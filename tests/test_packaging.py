"""The package as a user installs it: a wheel built from this checkout, installed into a
fresh virtual environment, run from a folder outside the checkout (presets shipped inside
the package, ``--version`` and provenance true, a clear error for the checkout-only data).

The environment reuses the dependencies already installed for the tests (a ``.pth`` file
adds their site-packages after its own), so nothing is downloaded; the wheel itself is
installed with ``--no-deps --no-index --ignore-installed`` so the checkout's own (editable)
install is never touched.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from importlib import metadata
from pathlib import Path

import pytest

from autosynth.paths import REPO_ROOT
from tests.support.common import BUNNY_SMALL

#: what a source distribution carries (MANIFEST.in + pyproject): enough to build the wheel
SOURCES = ("src", "configs", "pyproject.toml", "setup.py", "MANIFEST.in", "README.md")
LABELS = "2,2,2,2,2,2,2,2,2,2,2"


def _run(cmd, cwd, env=None, timeout=600):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv folder, environment, work folder outside the checkout, wheel) with the wheel installed."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src-copy"  # build from a copy: the checkout gets no build/ or egg-info
    src.mkdir()
    for name in SOURCES:
        p = REPO_ROOT / name
        (shutil.copytree if p.is_dir() else shutil.copy2)(p, src / name)
    shutil.rmtree(src / "src" / "autosynth.egg-info", ignore_errors=True)
    dist = tmp / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, src], cwd=tmp)
    wheels = list(dist.glob("autosynth-*.whl"))
    assert len(wheels) == 1, wheels
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    py = venv / "bin" / "python"
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp).stdout.strip())
    # the test environment's dependencies (torch, trimesh, ...), after the venv's own packages
    deps = [sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]]
    (site / "_autosynth_test_deps.pth").write_text("\n".join(dict.fromkeys(deps)) + "\n")
    _run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--ignore-installed", wheels[0]], cwd=tmp)
    work = tmp / "elsewhere"  # a folder outside the checkout
    work.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "AUTOSYNTH_DEBUG", "AUTOSYNTH_CONFIG_DIR", "AUTOSYNTH_DATA", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["OMP_NUM_THREADS"] = "1"
    return venv, env, work, wheels[0]


@pytest.mark.slow
def test_installed_wheel_runs_outside_the_checkout(installed):
    import zipfile

    venv, env, work, wheel = installed
    exe = venv / "bin" / "autosynth"
    # every preset of configs/ is inside the wheel (globbed at build time, not a fixed list)
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"autosynth/presets/{p.name}" for p in (REPO_ROOT / "configs").glob("*.yaml")} <= names
    # the installed copy is the one that runs, not the checkout
    where = _run([venv / "bin" / "python", "-c", "import autosynth, autosynth.paths as p; "
                  "print(autosynth.__file__); print(p.config_dir())"], cwd=work, env=env).stdout.split()
    assert where[0].startswith(str(venv)) and where[1].startswith(str(venv)), where
    version = metadata.version("autosynth")
    r = _run([exe, "--version"], cwd=work, env=env)
    assert r.stdout.strip() == f"autosynth {version}"
    r = _run([exe, "--help"], cwd=work, env=env)
    assert "fitness" in r.stdout and "search" in r.stdout and "pipeline" in r.stdout
    # a smoke trial from a packaged preset, its provenance carrying the installed version
    _run([exe, "fitness", "--preset", "smoke", "--labels", LABELS, "--target", BUNNY_SMALL, "--seed", "1",
          "--set", "fitness.iterations=2", "--out", "trial.json"], cwd=work, env=env)
    trial = json.loads((work / "trial.json").read_text())
    assert trial["fitness"] > 0 and trial["provenance"]["autosynth_version"] == version
    assert trial["provenance"]["code_version"] == version  # no git checkout around an installed copy
    # outside a checkout the preset's default target (shared data) is missing: say what to pass
    r = subprocess.run([str(exe), "fitness", "--preset", "smoke", "--labels", LABELS, "--out", "t2.json"],
                       cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "--target MESH" in r.stderr and "AUTOSYNTH_DATA" in r.stderr and "installed copy" in r.stderr
    assert not (work / "t2.json").exists()
