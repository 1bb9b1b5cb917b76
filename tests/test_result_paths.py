"""Result files of benchmarks/ and experiments/ hold no absolute path of the machine that wrote them."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from autosynth.io import relative_paths
from autosynth.paths import REPO_ROOT

ABSOLUTE = re.compile(r"(?<![\w.~/-])/(?!/)[^\s/'\"(),;:=]")  # a "/" starting a word: an absolute path


def _strings(x):
    if isinstance(x, str):
        yield x
    elif isinstance(x, dict):
        for k, v in x.items():
            yield from _strings(k)
            yield from _strings(v)
    elif isinstance(x, list):
        for v in x:
            yield from _strings(v)


def _absolute(obj) -> list[str]:
    return [s for s in _strings(obj) if ABSOLUTE.search(s)]


def test_relative_paths_rewrites_every_absolute_path(tmp_path):
    root = REPO_ROOT
    obj = {
        "out": str(root / "benchmarks" / "results" / "x.json"),
        "target": str(root.parent / "shared" / "data" / "bunny.ply"),
        "vs": f"median trial of {tmp_path / 'run'} (16 trials)",
        "argv": ["--out", str(root / "runs" / "a"), f"--cache={root / 'runs' / 'c'}"],
        str(root / "key"): Path(root / "p.json"),
        "kept": ["1/2 of the pairs", "km/h", "http://127.0.0.1:8265/api", "R@5deg", 3, 0.5, None],
    }
    out = relative_paths(obj)
    assert out["out"] == "benchmarks/results/x.json"
    assert out["target"] == "../shared/data/bunny.ply"
    assert out["vs"] == f"median trial of {os.path.relpath(tmp_path / 'run', root)} (16 trials)"
    assert out["argv"] == ["--out", "runs/a", "--cache=runs/c"]
    assert out["key"] == "p.json"
    assert out["kept"] == obj["kept"]
    assert _absolute(out) == [] and _absolute(obj)  # the check sees what the helper removes


@pytest.mark.slow
def test_bench_synth_writes_no_absolute_path(tmp_path):
    out = tmp_path / "bench_synth.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(REPO_ROOT / "benchmarks" / "bench_synth.py"), "--shapes", "2",
                        "--naive-shapes", "1", "--points", "32", "--rounds", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["args"]["out"] == os.path.relpath(out, REPO_ROOT)
    assert _absolute(res) == []


def test_experiments_save_json_writes_no_absolute_path(tmp_path, monkeypatch):
    sys.path.insert(0, str(REPO_ROOT / "experiments"))
    try:
        import _common
    finally:
        sys.path.remove(str(REPO_ROOT / "experiments"))
    monkeypatch.setattr(_common, "RESULTS_DIR", tmp_path)
    p = _common.save_json("t", {"run": str(REPO_ROOT / "runs" / "exp"), "rows": [{"ckpt": str(tmp_path / "best.pt")}]})
    res = json.loads(p.read_text())
    assert res["run"] == "runs/exp" and _absolute(res) == []
