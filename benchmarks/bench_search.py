"""Search machinery cost: overhead per trial and the speedup of parallel local workers.

1. Overhead per trial (journal append + fsync, ask/tell, scheduling, process IPC): a
   search whose fitness does no work (toy fitness, ``work=0``), minus the time spent
   inside the fitness call itself, for the serial and the local (2 workers) executors;
   the marginal cost per trial is the difference of two budgets, the rest is the fixed
   cost of a run (start-up, worker pool, final plots), reported separately.
   Quoted as a fraction of one trial measured in the same run: a toy trial of
   ``--trial-work`` SHA-256 rounds (default), one real quick-preset
   `autosynth.fitness.run_trial` (``--reference real``: minutes on 2 cores), or the
   median trial of an existing run folder (``--reference-run RUN``).
2. Speedup of 2 local workers over 1 on CPU-bound trials (toy fitness doing
   ``--trial-work`` rounds each, or real quick trials with ``--real-speedup``),
   same seed and budget, measured in the same run: the wall-clock ratio of whole runs, and
   the steady-state ratio (first trial start to last trial end; what matters for runs of
   minutes-long trials, where start-up is negligible).

Writes benchmarks/results/bench_search.json.

    python benchmarks/bench_search.py [--trials 16] [--trial-work 1000000] [--overhead-trials 200]
                                      [--reference toy|real] [--reference-run RUN] [--repeats 2] [--real-speedup]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

# the toy fitness is a test helper (tests/support/toy.py), imported by name here and in the
# worker processes: the repository root goes on both paths
ROOT = str(Path(__file__).resolve().parents[1])
sys.path.insert(0, ROOT)
os.environ["PYTHONPATH"] = os.pathsep.join([ROOT, *filter(None, [os.environ.get("PYTHONPATH")])])

from autosynth.config import load_preset  # noqa: E402
from autosynth.io import provenance, relative_paths, write_json  # noqa: E402
from autosynth.search.driver import run_search  # noqa: E402
from autosynth.search.executors import execute_trial  # noqa: E402

TOY = "tests.support.toy:fitness"
RESULTS = Path(__file__).resolve().parent / "results" / "bench_search.json"


def _toy_cfg(work: int, preset: str = "smoke"):
    return load_preset(preset, [f"search.fitness={TOY}", f"search.toy.work={work}", "search.gallery=0"])


def _search(cfg, executor, workers, trials, population, seed=0):
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = run_search(cfg, out=Path(d) / "run", executor=executor, workers=workers, trials=trials,
                         population=population, seed=seed)
        wall = time.perf_counter() - t0
    inside = sum(r["seconds"] or 0.0 for r in res.records)
    return wall, inside, res


def _span(records) -> float:
    """Seconds from the first trial's start to the last trial's end (steady-state
    throughput: excludes start-up, pool creation and the final plots)."""
    import datetime

    ts = [datetime.datetime.fromisoformat(r[k]).timestamp() for r in records for k in ("started", "finished")]
    return max(ts) - min(ts)


def quick_trial_seconds(kind: str, run: str | None, workers: int = 2) -> tuple[str, float | None]:
    """Duration of one quick trial: from a finished run's journal (median), by running one
    real `run_trial` on the quick preset with the threads a ``workers``-process pool gives
    each trial (minutes on 2 cores), or None (the caller times a toy trial)."""
    if run:
        from autosynth.search.journal import read_journal

        secs = [r["seconds"] for r in read_journal(Path(run) / "journal.jsonl").records if r.get("seconds")]
        if not secs:
            raise SystemExit(f"{run}: no timed trial in the journal")
        return f"median trial of {run} ({len(secs)} trials)", statistics.median(secs)
    if kind == "real":
        from autosynth.policy import Policy

        cores = len(os.sched_getaffinity(0))
        cfg = load_preset("quick", [f"threads={max(1, cores // workers)}"])
        pol = Policy.from_labels([4] * 11).to_dict()
        out = execute_trial("autosynth.fitness:run_trial", pol, None, cfg, 0)
        if not out["ok"]:
            raise RuntimeError(f"reference quick trial failed: {out['error']}")
        return f"real quick trial (run_trial, quick preset, {cfg['threads']} thread(s))", out["seconds"]
    return "toy trial", None  # filled by the caller


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=16, help="trials per speedup run")
    ap.add_argument("--population", type=int, default=4)
    ap.add_argument("--trial-work", type=int, default=1_000_000, help="SHA-256 rounds per toy trial")
    ap.add_argument("--overhead-trials", type=int, default=200)
    ap.add_argument("--reference", choices=("real", "toy"), default="toy",
                    help="what 'one trial' is: a toy trial (fast) or one real quick-preset trial (minutes)")
    ap.add_argument("--reference-run", default=None, help="use the median trial time of this run folder")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved repeats of the speedup runs (best kept)")
    ap.add_argument("--real-speedup", action="store_true", help="speedup on real quick trials (slow)")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads per trial in both runs (0: all cores for 1 worker, 1 each for 2); "
                         "1 compares the same per-worker compute")
    a = ap.parse_args()

    rows = []
    # -- overhead ------------------------------------------------------------------
    zero = _toy_cfg(0)
    over, fixed = {}, {}
    small = max(a.population, a.overhead_trials // 4)
    for executor, workers in (("serial", 1), ("local", 2)):
        # marginal cost of a trial: difference of two budgets (removes start-up, pool
        # creation and the final plots, which are paid once per run)
        w_big, in_big, _ = _search(zero, executor, workers, a.overhead_trials, a.population)
        w_small, in_small, _ = _search(zero, executor, workers, small, a.population)
        per = ((w_big - in_big / workers) - (w_small - in_small / workers)) / (a.overhead_trials - small)
        over[f"{executor}x{workers}"] = per
        fixed[f"{executor}x{workers}"] = (w_small - in_small / workers) - per * small
    ref_name, ref_s = quick_trial_seconds(a.reference, a.reference_run)
    if ref_s is None:
        toy = _toy_cfg(a.trial_work)
        from autosynth.policy import Policy

        pol = Policy.from_labels([4] * 11).to_dict()
        ref_s = statistics.median(execute_trial(TOY, pol, None, toy, i)["seconds"] for i in range(3))
        ref_name = f"toy trial ({a.trial_work} SHA-256 rounds)"
    for k, v in over.items():
        rows.append({"measure": f"overhead per trial, {k}", "seconds": v, "ratio": v / ref_s,
                     "vs": ref_name})
        rows.append({"measure": f"fixed cost per run (start, pool, plots), {k}", "seconds": fixed[k],
                     "ratio": fixed[k] / ref_s, "vs": ref_name})

    # -- speedup -------------------------------------------------------------------
    if a.real_speedup:
        cfg = load_preset("quick", ["search.gallery=0"] + ([f"threads={a.threads}"] if a.threads else []))
        what = "real quick trials"
    else:
        cfg = _toy_cfg(a.trial_work)
        what = f"toy trials ({a.trial_work} rounds)"
    # interleaved repeats, best of each: the box is shared, so the minimum is the run
    # least disturbed by other load
    load_before = os.getloadavg()[0]
    w1s, w2s, s1s, s2s = [], [], [], []
    for _ in range(a.repeats):
        for ws, ss, n in ((w1s, s1s, 1), (w2s, s2s, 2)):
            wall, _, res = _search(cfg, "local", n, a.trials, a.population, seed=1)
            ws.append(wall)
            ss.append(_span(res.records))
    w1, w2 = min(w1s), min(w2s)
    s1, s2 = min(s1s), min(s2s)
    rows.append({"measure": f"local x1, {a.trials} {what}", "seconds": w1, "ratio": 1.0, "vs": "local x1"})
    rows.append({"measure": f"local x2, {a.trials} {what}", "seconds": w2, "ratio": w1 / w2, "vs": "local x1"})
    rows.append({"measure": "local x1, first trial start to last trial end", "seconds": s1, "ratio": 1.0,
                 "vs": "local x1 (span)"})
    rows.append({"measure": "local x2, first trial start to last trial end", "seconds": s2, "ratio": s1 / s2,
                 "vs": "local x1 (span)"})

    print(f"{'measure':58s} {'seconds':>10s} {'ratio':>9s}  vs")
    for r in rows:
        print(f"{r['measure']:58s} {r['seconds']:10.4f} {r['ratio']:9.3g}  {r['vs']}")
    print(f"reference trial: {ref_name}: {ref_s:.3f} s; speedup 2 workers / 1: {w1 / w2:.2f}x wall, "
          f"{s1 / s2:.2f}x steady state "
          f"(best of {a.repeats}; load average {load_before:.1f} on {len(os.sched_getaffinity(0))} cores)")
    results = RESULTS.with_name(f"bench_search_threads{a.threads}.json") if a.threads else RESULTS
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run
    write_json(results, relative_paths({
        "rows": rows, "reference_trial": {"what": ref_name, "seconds": ref_s},
        "overhead_fraction": {k: v / ref_s for k, v in over.items()},
        "overhead_seconds": over, "fixed_seconds": fixed,
        "speedup_2_over_1": w1 / w2, "speedup_2_over_1_steady_state": s1 / s2, "spans_x1": s1s, "spans_x2": s2s, "speedup_trials": what, "walls_x1": w1s, "walls_x2": w2s,
        "loadavg_1min_before": load_before, "loadavg_1min_after": os.getloadavg()[0],
        "cores": len(os.sched_getaffinity(0)),
        "args": vars(a), "machine_limit": matmul_reference(), "provenance": provenance(benchmark="bench_search"),
    }))
    print(f"wrote {results}")


if __name__ == "__main__":
    main()
