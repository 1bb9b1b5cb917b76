"""End to end: `autosynth pipeline` on the smoke preset, caching, kill -9 + resume, bad input."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.common import BUNNY_SMALL, run_cli, run_main

pytestmark = pytest.mark.slow

# trials = population: the search is its initial population, whose policies and trial
# seeds depend only on the run seed and the trial number, so with two workers the result
# does not depend on which trial finishes first, and a killed-and-resumed run can be
# compared with an uninterrupted one to the last bit (children are asked at a moment that
# depends on which results are in; the search tests cover them)
#
# the evaluation scores 3 instances per dataset (not the preset's 8) and validation uses 2
# pairs: every method and metric still runs on both datasets, each pipeline run ~15 s less
SMOKE = ["--preset", "smoke", "--target", str(BUNNY_SMALL), "--set", "search.trials=4",
         "--set", "eval.max_instances=3", "--set", "registration.train.val_pairs=2"]
KEYS = ("R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR")
BOP_FRACTIONS = np.round(np.arange(0.05, 0.51, 0.05), 3)  # BOP'19 MSSD thresholds (x diameter)
MSPD_PX = np.arange(5.0, 51.0, 5.0)  # BOP'19 MSPD thresholds, pixels at 640 px image width


def _recomputed(run: Path, dataset: str, label: str) -> dict:
    """A method's summary recomputed from the per-instance errors of instances.csv with
    the definitions (fraction of instances under each threshold; BOP'19 recalls averaged
    over the thresholds, one estimate per instance here), independently of the scorer."""
    import csv

    from PIL import Image

    with open(run / "eval" / dataset / "instances.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["method"] == label]
    info = json.loads((run / "bop" / dataset / "models" / "models_info.json").read_text())
    f = {k: np.array([float(r[k]) for r in rows]) for k in ("rot_err_deg", "trans_err_cm", "add_over_d", "mssd_mm",
                                                              "mspd_px")}
    diam = np.array([info[str(int(r["obj_id"]))]["diameter"] for r in rows])
    width = np.array([Image.open(run / "bop" / dataset / "test" / f"{int(r['scene_id']):06d}" / "depth"
                                 / f"{int(r['im_id']):06d}.png").size[0] for r in rows])
    out = {"n": len(rows)}
    for k in (5, 10, 20):
        out[f"R@{k}deg"] = float(np.mean(f["rot_err_deg"] < k))
    for k in (1, 2, 5):
        out[f"t@{k}cm"] = float(np.mean(f["trans_err_cm"] < k))
    out["ADD@0.1d"] = float(np.mean(f["add_over_d"] < 0.1))
    out["AR_MSSD"] = float(np.mean(f["mssd_mm"][:, None] < BOP_FRACTIONS[None] * diam[:, None]))
    out["AR_MSPD"] = float(np.mean(f["mspd_px"][:, None] < MSPD_PX[None] * (width[:, None] / 640.0)))
    return out


def _check_complete(run: Path) -> dict:
    assert (run / "report.md").is_file()
    best = json.loads((run / "best_policy.json").read_text())
    assert set(best) >= {"policy", "fitness"} and len(best["policy"]) == 11
    for net in ("bpnet", "idam"):
        assert (run / "models" / f"{net}-searched").is_dir()
    summaries = sorted((run / "eval").glob("*/summary.json"))
    assert len(summaries) == 2, "one evaluation per rendered dataset (lmo, tudl)"
    for s in summaries:
        summary = json.loads(s.read_text())
        assert len(summary) == 5, (s, list(summary))  # icp, fgr, ransac, IDAM, BPNet
        for method, m in summary.items():
            assert {"n", *KEYS} <= set(m), (s, method)
            want = _recomputed(run, s.parent.name, m["label"])
            assert want["n"] == m["n"] > 0
            for k, v in want.items():
                assert m[k] == pytest.approx(v, abs=1e-12), (s, method, k)
            assert 0.0 <= m["AR_VSD"] <= 1.0  # VSD needs the renderings: not recomputed here
            assert m["AR"] == pytest.approx((m["AR_VSD"] + m["AR_MSSD"] + m["AR_MSPD"]) / 3, abs=1e-12)
    report = (run / "report.md").read_text()
    assert "BPNet-AutoSynth" in report and "IDAM-AutoSynth" in report and "ICP" in report
    return best


def _results(run: Path) -> dict:
    """What a seed determines: the search journal without timings, the best policy, the
    evaluation numbers of every method (method names without the run folder)."""
    from autosynth.search.journal import deterministic_view, read_journal

    best = json.loads((run / "best_policy.json").read_text())
    out = {"journal": deterministic_view(read_journal(run / "search" / "journal.jsonl").records),
           "best": (best["policy"], best["fitness"])}
    for s in sorted((run / "eval").glob("*/summary.json")):
        for method, m in json.loads(s.read_text()).items():
            out[(s.parent.name, method.replace(f"{run}/", ""))] = {k: m[k] for k in ("n", *KEYS)}
    return out


def _files(run: Path) -> dict:
    import hashlib

    return {str(p.relative_to(run)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted smoke pipeline run (shared: the kill test compares with it)."""
    run = tmp_path_factory.mktemp("pipeline") / "run"
    r = run_cli("pipeline", *SMOKE, "--out", str(run), timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return run, _check_complete(run), _results(run)


def test_pipeline_smoke_then_cached(reference, capsys):
    run, best, results = reference
    # second run: every stage cached. The report is written again (report.md, its marker,
    # the figures it copies, pipeline.json's provenance); no other file may be touched:
    # a stage that redid its work would rewrite its outputs and markers
    before = _files(run)
    r2 = run_cli("pipeline", *SMOKE, "--out", str(run), "--resume", timeout=300)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "stage search: cached" in r2.stderr and "stage bop: cached" in r2.stderr
    after = _files(run)
    assert after.keys() == before.keys(), sorted(after.keys() ^ before.keys())
    rewritten = {"report.md", "pipeline.json", "stages/report.json"}
    changed = sorted(k for k in before if k not in rewritten and after[k][1] != before[k][1])
    touched = sorted(k for k in before if k not in rewritten and not k.startswith("figures/")
                     and after[k][0] != before[k][0])
    assert not changed and not touched, f"a cached stage redid work: changed {changed}, rewritten {touched}"
    assert json.loads((run / "best_policy.json").read_text()) == best
    assert _results(run) == results
    # the same folder without --resume is refused, a different config too (the entry point
    # in-process: the refusals come before any work; test_pipeline_bad_input runs real ones)
    capsys.readouterr()
    assert run_main("pipeline", *SMOKE, "--out", str(run)) == 2
    assert "--resume" in capsys.readouterr().err
    assert run_main("pipeline", *SMOKE, "--out", str(run), "--resume", "--set", "seed=5") == 2
    assert "seed" in capsys.readouterr().err
    assert _files(run) == after, "a refused run touched the folder"


def test_pipeline_report_names_networks_fitness_preset_and_code_version(reference):
    """report.md's header and the evaluation files say which network made each learned row (from
    its checkpoint), the fitness definition, the preset and the code version; IDAM rows carry
    their caveat with the paper's numbers (issue 41)."""
    from autosynth.io import code_version
    from autosynth.labels import fitness_label, idam_caveat
    from autosynth.registration.learned.describe import describe_run

    run, _, _ = reference
    report = (run / "report.md").read_text()
    head = report.split("## Searched policy")[0]
    assert "- Preset: `smoke`" in head and f"- Fitness: {fitness_label('target')}" in head
    commit = code_version().split("+")[0]  # "+dirty" may differ from the run's (a file edited since)
    assert re.search(rf"- Code version: `{re.escape(commit)}(\+dirty)?`", head), head
    for net, name in (("bpnet", "BPNet"), ("idam", "IDAM")):  # smoke trains BPNet's own network, IDAM on GNN
        d = describe_run(run / "models" / f"{net}-searched")
        assert d["name"] == name and d["preset"] == "smoke" and d["fitness"] == "target"
        assert d["code_version"].split("+")[0] == commit
        assert (f"| `models/{net}-searched` | {name} | {d['path']} | {d['parameters']:,} | {d['steps']} | `smoke` | "
                f"`target` | `{d['code_version']}` |") in head
    for ds in ("lmo", "tudl"):
        section = report.split(f"## Registration on `{ds}`")[1].split("## ")[0]
        assert "| IDAM-AutoSynth |" in section and f"Note on IDAM-AutoSynth: {idam_caveat(ds)}" in section
        summary = json.loads((run / "eval" / ds / "summary.json").read_text())
        nets = {m["label"]: m["network"]["name"] for m in summary.values() if "network" in m}
        assert nets == {"bpnet-searched": "BPNet", "idam-searched": "IDAM"}
        meta = json.loads((run / "eval" / ds / "report.json").read_text())
        assert meta["provenance"]["code_version"].split("+")[0] == commit and meta["provenance"]["preset"] == "smoke"
        assert sorted(n["name"] for n in meta["networks"].values()) == ["BPNet", "IDAM"]
        table = (run / "eval" / ds / "table.md").read_text()
        assert "| bpnet-searched (BPNet) |" in table and idam_caveat(ds) in table
    assert "R@5deg 0.40, AR 0.474 on TUD-L, Table 1" in report and "R@5deg 0.14, AR 0.303 on LM-O, Table 3" in report


def _kill_when(cmd, ready, what: str, timeout: float = 600):
    """Start the pipeline, SIGKILL its process group as soon as ``ready()`` holds (a
    marker of progress), and check the run was still going when the kill landed."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + timeout
    while not ready() and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert ready(), f"no progress marker ({what}) before the run ended or timed out"
    assert p.poll() is None, f"the run ended before it could be killed {what}"
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()


def _lines(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def test_pipeline_kill9_and_resume(tmp_path, reference):
    run = tmp_path / "run"
    stages = run / "stages"
    cmd = [sys.executable, "-m", "autosynth", "pipeline", *SMOKE, "--out", str(run), "--resume"]
    # 1. in the search: after the first trial is journalled, before the last
    _kill_when(cmd, lambda: _lines(run / "search" / "journal.jsonl") >= 1, "in the search")
    assert 1 <= _lines(run / "search" / "journal.jsonl") < 4 and not (stages / "search.json").exists()
    # 2. in training: BPNet has written a checkpoint (every 3 of its 6 steps), IDAM is not done
    _kill_when(cmd, lambda: (run / "models" / "bpnet-searched" / "last.pt").exists(), "in training")
    assert (stages / "search.json").exists() and (stages / "data-searched.json").exists()
    assert not (stages / "train-idam-searched.json").exists()
    # 3. in the evaluation: the BOP scenes are rendered, the report is not written
    _kill_when(cmd, lambda: (stages / "bop.json").exists(), "in the evaluation")
    assert not (run / "report.md").exists() and len(list(stages.glob("evaluate-*.json"))) < 2
    r = run_cli("pipeline", *SMOKE, "--out", str(run), "--resume", timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    _check_complete(run)
    # the same numbers as the uninterrupted run
    _, _, want = reference
    got = _results(run)
    assert got.keys() == want.keys()
    for k in want:
        assert got[k] == want[k], k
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
