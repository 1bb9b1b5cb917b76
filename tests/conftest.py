"""Shared fixtures (the real data folder, a tiny BOP dataset), the slow files first; the helpers
the tests import live in `tests.support` (`tests.support.common`: data paths, the CLI runners)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# `tests.support` (helpers such as the toy fitness ``tests.support.toy:fitness``) is imported
# by name in this process, in worker processes (forkserver, Ray) and in the CLI subprocesses:
# put the repository root on the path of all of them.
ROOT = str(Path(__file__).resolve().parents[1])
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
if ROOT not in os.environ.get("PYTHONPATH", "").split(os.pathsep):
    os.environ["PYTHONPATH"] = os.pathsep.join([ROOT, *filter(None, [os.environ.get("PYTHONPATH")])])

from tests.support.common import DATA  # noqa: E402 - after the path above


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"shared data folder not found at {DATA} (set AUTOSYNTH_DATA)")
    return DATA


@pytest.fixture(scope="session", autouse=True)
def _few_threads():
    # keep tests from oversubscribing the two cores: under pytest-xdist (`make test` runs two
    # workers) each worker's in-process torch work gets one thread
    import torch

    torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else min(2, torch.get_num_threads()))
    yield


#: the files whose tests take longest (end-to-end runs): collected first, so that with
#: `pytest -n 2 --dist loadfile` they start at once instead of forming the tail of the run
SLOW_FILES = ("test_pipeline.py", "cli/test_train.py", "registration/pairs/test_bop_items.py",
              "registration/learned/test_bpnet_fast.py", "cli/test_search.py", "nn/test_surrogate.py", "test_runfolder.py")
HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    # stable: file order kept otherwise
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).resolve().relative_to(HERE).as_posix(), len(SLOW_FILES)))


# ---- evaluation: a tiny BOP dataset rendered from the real LM-O models ----------
@pytest.fixture(scope="session")
def bop_scenes(tmp_path_factory, data_dir):
    """A BOP root holding ``lmo``: 1 scene x 2 images, 320 x 240, exact depth, one occluder."""
    from autosynth.eval.render_bop import SceneOptions, named_camera, write_scenes
    from autosynth.geometry.sensor import NoiseModel

    root = tmp_path_factory.mktemp("bop")
    write_scenes(root, "lmo", data_dir / "bop_lmo" / "models", 1, 2, seed=3, noise=NoiseModel.none(),
                 camera=named_camera("lm", 0.5), options=SceneOptions(occluders=1, distance_m=(0.5, 0.7)))
    return root
