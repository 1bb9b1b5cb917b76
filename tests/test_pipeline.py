"""End to end: `autosynth pipeline` on the smoke preset, caching, kill -9 + resume, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BUNNY_SMALL, run_cli

pytestmark = pytest.mark.slow

SMOKE = ["--preset", "smoke", "--target", str(BUNNY_SMALL)]


def _check_complete(run: Path) -> dict:
    assert (run / "report.md").is_file()
    best = json.loads((run / "best_policy.json").read_text())
    assert set(best) >= {"policy", "fitness"} and len(best["policy"]) == 11
    for net in ("bpnet", "idam"):
        assert (run / "models" / f"{net}-searched").is_dir()
    summaries = sorted((run / "eval").glob("*/summary.json"))
    assert summaries, "no evaluation summary"
    keys = {"n", "R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d",
            "AR_VSD", "AR_MSSD", "AR_MSPD", "AR"}
    for s in summaries:
        summary = json.loads(s.read_text())
        assert summary, s
        for method, m in summary.items():
            assert keys <= set(m), (s, method)
            for k in keys - {"n"}:
                assert 0.0 <= m[k] <= 1.0
    report = (run / "report.md").read_text()
    assert "BPNet-AutoSynth" in report and "IDAM-AutoSynth" in report and "ICP" in report
    return best


def test_pipeline_smoke_then_cached(tmp_path):
    run = tmp_path / "run"
    r = run_cli("pipeline", *SMOKE, "--out", str(run), timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    best = _check_complete(run)
    # second run: every stage cached
    t0 = time.perf_counter()
    r2 = run_cli("pipeline", *SMOKE, "--out", str(run), "--resume", timeout=300)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert time.perf_counter() - t0 < 60
    assert "stage search: cached" in r2.stderr
    assert json.loads((run / "best_policy.json").read_text()) == best
    # the same folder without --resume is refused, a different config too
    r3 = run_cli("pipeline", *SMOKE, "--out", str(run))
    assert r3.returncode == 2 and "--resume" in r3.stderr
    r4 = run_cli("pipeline", *SMOKE, "--out", str(run), "--resume", "--set", "seed=5")
    assert r4.returncode == 2 and "seed" in r4.stderr


def test_pipeline_kill9_and_resume(tmp_path):
    run = tmp_path / "run"
    rng = np.random.default_rng(0)
    cmd = [sys.executable, "-m", "autosynth", "pipeline", *SMOKE, "--out", str(run), "--resume"]
    for _ in range(3):
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(float(rng.uniform(3.0, 20.0)))
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    r = run_cli("pipeline", *SMOKE, "--out", str(run), "--resume", timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    _check_complete(run)
    # no temporary half-written file is left anywhere
    assert not [p for p in run.rglob(".*.tmp")]


def test_pipeline_bad_input(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    r = run_cli("pipeline", "--preset", "smoke", "--target", str(bad), "--out", str(tmp_path / "r1"))
    assert r.returncode == 2 and "bad.ply" in r.stderr
    assert not (tmp_path / "r1").exists()
    notbop = tmp_path / "notbop"
    (notbop / "lmo").mkdir(parents=True)
    r = run_cli("pipeline", *SMOKE, "--bop-root", str(notbop), "--dataset", "lmo", "--out", str(tmp_path / "r2"))
    assert r.returncode == 2 and "lmo" in r.stderr
    assert not (tmp_path / "r2").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.txt").write_text("someone else's")
    r = run_cli("pipeline", *SMOKE, "--out", str(other))
    assert r.returncode == 2 and "--force" in r.stderr
    assert (other / "results.txt").exists()
