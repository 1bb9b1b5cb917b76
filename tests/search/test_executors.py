"""Executors (serial, local processes, real local Ray) and fault handling in run_search."""

from __future__ import annotations

import os
import time

import pytest

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.search.driver import run_search, trial_seed
from autosynth.search.executors import LocalExecutor, SerialExecutor, execute_trial, make_executor, resolve_fitness
from autosynth.search.journal import deterministic_view, read_journal
from tests.support.toy import DEFAULT_OPTIMUM, _fault_hit, closed_form
from tests.support.toy import fitness as toy_fitness

TOY = "tests.support.toy:fitness"
POLICY = dict(zip(("rotation", "translation", "scale", "shear_x", "shear_y", "shear_z", "stretch_x",
                   "stretch_y", "stretch_z", "num_primitives", "truncation"), [2] * 11))


def toy_cfg(*sets):
    return load_preset("smoke", [f"search.fitness={TOY}", *sets])


def not_a_dict(policy, target, config, seed):
    return 3.0


def test_execute_trial_outcomes():
    cfg = toy_cfg()
    ok = execute_trial(TOY, POLICY, None, cfg, 1)
    assert ok["ok"] and ok["fitness"] == closed_form([2] * 11, DEFAULT_OPTIMUM)
    assert ok["worker"].endswith(f":{os.getpid()}") and ok["seconds"] >= 0 and "digest" in ok["result"]
    bad = execute_trial(TOY, POLICY, None, toy_cfg("search.toy.fault=raise", "search.toy.fault_rate=1"), 1)
    assert not bad["ok"] and bad["fitness"] is None and bad["error"].startswith("RuntimeError: toy fault")
    nan = execute_trial(TOY, POLICY, None, toy_cfg("search.toy.fault=nan", "search.toy.fault_rate=1"), 1)
    assert not nan["ok"] and "not finite" in nan["error"]
    wrong = execute_trial(f"{__name__}:not_a_dict", POLICY, None, cfg, 1)
    assert not wrong["ok"] and "expected a dict" in wrong["error"]


def test_resolve_fitness_errors():
    assert resolve_fitness(TOY) is toy_fitness
    for bad, msg in (("nocolon", "module:function"), ("no_such_mod_xyz:f", "cannot import"),
                     ("tests.support.toy:nope", "has no function")):
        with pytest.raises(InputError, match=msg):
            resolve_fitness(bad)
    with pytest.raises(InputError, match="unknown executor 'gpu'.*local, ray, serial"):
        make_executor("gpu")


def test_toy_work_is_real_and_deterministic():
    cfg = toy_cfg("search.toy.work=5000")
    a, b = toy_fitness(POLICY, None, cfg, 3), toy_fitness(POLICY, None, cfg, 3)
    c = toy_fitness(POLICY, None, cfg, 4)
    assert a["digest"] == b["digest"] != c["digest"] and a["fitness"] == c["fitness"]


def _drain(ex, n):
    got = {}
    while len(got) < n:
        for k, o in ex.wait(timeout=60):
            got[k] = o
    return got


def test_local_executor_matches_serial_and_survives_a_killed_worker():
    cfg = toy_cfg("search.toy.work=2000")
    ser, loc = SerialExecutor(), LocalExecutor(workers=2)
    try:
        want = {}
        for i in range(4):
            ser.submit(i, TOY, POLICY, None, cfg, i)
            want.update(dict(ser.wait()))
            loc.submit(i, TOY, POLICY, None, cfg, i)
        got = _drain(loc, 4)
        assert {k: v["fitness"] for k, v in got.items()} == {k: v["fitness"] for k, v in want.items()}
        assert {k: v["result"]["digest"] for k, v in got.items()} == {k: v["result"]["digest"] for k, v in want.items()}
        kill = toy_cfg("search.toy.fault=kill", "search.toy.fault_rate=1")
        loc.submit("k", TOY, POLICY, None, kill, 0)
        out = _drain(loc, 1)
        assert out["k"]["died"] and out["k"]["alone"] and not out["k"]["ok"]
        assert loc.rebuilds == 1
        loc.submit("after", TOY, POLICY, None, cfg, 5)  # the rebuilt pool works
        assert _drain(loc, 1)["after"]["ok"]
    finally:
        loc.shutdown()


@pytest.mark.parametrize("fault", ["raise", "nan", "kill"])
def test_faults_are_recorded_retried_and_search_completes(tmp_path, fault):
    cfg = toy_cfg(f"search.toy.fault={fault}", "search.toy.fault_rate=0.35", "search.trials=14",
                  "search.population=4", "search.retries=1", "search.toy.work=2000")
    res = run_search(cfg, out=tmp_path / "run", executor="local", workers=2, seed=5)
    recs = read_journal(tmp_path / "run" / "journal.jsonl").records
    assert res.finished and len(recs) == 14 and sorted(r["trial"] for r in recs) == list(range(14))
    retried = [r for r in recs if r["attempts"]]
    assert retried, "fault rate 0.35 must hit some trials"
    for r in retried:
        assert all(a["error"] for a in r["attempts"])
        if fault == "kill":
            assert "worker process died" in r["attempts"][-1]["error"]
            # only the culprit is charged: every charged attempt really was a killing one
            for att in r["attempts"]:
                assert _fault_hit(r["labels"], att["seed"], 0.35), (r["trial"], att)
        if r["status"] == "failed":
            assert len(r["attempts"]) == 2 and r["error"] and r["fitness"] is None
        else:  # a retry (other seed) succeeded
            assert r["seed"] == trial_seed(5, r["trial"], len(r["attempts"]))
    failed = {r["trial"] for r in recs if r["status"] == "failed"}
    assert not failed & {r["parent"] for r in recs}, "a failed trial is never a parent"
    assert res.best is not None and res.best["status"] == "ok"


def test_serial_and_local_runs_agree(tmp_path):
    cfg = toy_cfg("search.trials=12", "search.toy.work=100000")
    a = run_search(cfg, out=tmp_path / "a", executor="serial", seed=2)
    b = run_search(cfg, out=tmp_path / "b", executor="local", workers=1, seed=2)
    assert deterministic_view(a.records, sort=False) == deterministic_view(b.records, sort=False)
    c = run_search(cfg, out=tmp_path / "c", executor="local", workers=2, seed=2, strategy="random")
    d = run_search(cfg, out=tmp_path / "d", executor="serial", seed=2, strategy="random")
    assert deterministic_view(c.records) == deterministic_view(d.records)
    # two workers really ran the trials: two worker processes (host:pid), neither of them
    # this one, each running some of the trials (the serial runs used this process)
    import os
    import platform

    me = f"{platform.node()}:{os.getpid()}"
    workers = {r["worker"] for r in c.records}
    assert len(workers) == 2 and me not in workers, workers
    assert {r["worker"] for r in d.records} == {me}


@pytest.mark.ray
@pytest.mark.slow
def test_ray_executor_on_a_real_local_instance(tmp_path):
    ray = pytest.importorskip("ray")
    cfg = toy_cfg("search.trials=10", "search.toy.work=1000")
    local1 = run_search(cfg, out=tmp_path / "l1", executor="local", workers=1, seed=4)
    local2 = run_search(cfg, out=tmp_path / "l2", executor="local", workers=2, seed=4, strategy="random")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        r1 = run_search(cfg, out=tmp_path / "r1", executor="ray", workers=1, seed=4)
        r2 = run_search(cfg, out=tmp_path / "r2", executor="ray", workers=2, seed=4, strategy="random")
        assert deterministic_view(r1.records) == deterministic_view(local1.records)
        assert deterministic_view(r2.records) == deterministic_view(local2.records)
        assert all(r["worker"] and not r["worker"].endswith(f":{os.getpid()}") for r in r1.records)
        kill = toy_cfg("search.trials=6", "search.population=3", "search.toy.fault=kill",
                       "search.toy.fault_rate=0.4", "search.retries=0")
        rk = run_search(kill, out=tmp_path / "rk", executor="ray", workers=2, seed=1, strategy="random")
        died = [r for r in rk.records if r["status"] == "failed"]
        assert rk.finished and len(rk.records) == 6 and died
        assert all("WorkerCrashed" in r["error"] or "died" in r["error"] for r in died)
    finally:
        ray.shutdown()


def busy_with_marker(policy, target, config, seed):
    """Test fitness: announces itself in a marker file, then works for about a minute."""
    from pathlib import Path

    Path(config["marker"]).write_text(str(os.getpid()))
    return toy_fitness(policy, target, {"search": {"toy": {"work": 80_000_000}}}, seed)


def test_pool_crash_marks_every_running_task_as_a_suspect(tmp_path):
    loc = LocalExecutor(workers=2)
    try:
        marker = tmp_path / "started"
        kill = toy_cfg("search.toy.fault=kill", "search.toy.fault_rate=1", "search.toy.work=200000")
        loc.submit("innocent", f"{__name__}:busy_with_marker", POLICY, None, {"marker": str(marker)}, 0)
        deadline = time.time() + 60
        while not marker.exists() and time.time() < deadline:
            time.sleep(0.05)
        loc.submit("killer", TOY, POLICY, None, kill, 0)  # while the innocent is running
        out = _drain(loc, 2)
        assert out["killer"]["died"] and out["innocent"]["died"], out
        assert not out["killer"]["alone"] and not out["innocent"]["alone"]
    finally:
        loc.shutdown()


def test_run_search_charges_only_the_killer(tmp_path):
    # every policy with rotation label 0 kills its worker; the others must never be charged
    res = run_search(toy_cfg("search.trials=10", "search.population=4", "search.retries=1",
                             "search.toy.work=300000", f"search.fitness={__name__}:kill_if_rotation_0"),
                     out=tmp_path / "run", executor="local", workers=2, seed=3, strategy="random")
    for r in res.records:
        if r["labels"][0] == 0:
            assert r["status"] == "failed" and len(r["attempts"]) == 2
        else:
            assert r["status"] == "ok" and r["attempts"] == [], r
    assert any(r["labels"][0] == 0 for r in res.records)


def kill_if_rotation_0(policy, target, config, seed):
    if policy["rotation"] == 0:
        os.kill(os.getpid(), 9)
    return toy_fitness(policy, target, config, seed)
