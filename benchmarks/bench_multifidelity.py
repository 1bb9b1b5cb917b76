"""Multi-fidelity search against the plain quick search, at equal training compute.

For each search seed, two evolution searches on the bunny target (quick preset, one
torch thread per trial, ``--workers`` trials at a time):

* **plain**: the quick search as it shipped when this was measured (population 6, M = 12
  trials of ``fitness.iterations`` = 500);
* **multi-fidelity**: the same population and M, ``search.rungs`` (default
  ``[250, 1000]``) and ``search.eta`` 3: every child is trained for 250 iterations and the
  best third of those told at that rung continue to 1000 from their checkpoint. In
  expectation this is the same number of training iterations as the plain search
  (12 x 250 + 4 x 750 = 12 x 500); the iterations each run really trained and its
  wall-clock time are measured and reported next to each other.

The best policy of each search is then scored the way the paper's fitness is meant: a
surrogate trained for ``--eval-iterations`` (default 8000) on a fresh D_syn of that policy,
with evaluation seeds ``--eval-seeds`` shared by every search (so two searches that pick
the same policy get the same score). Reported per seed and over seeds: the 8000-iteration
fitness of both bests, the paired difference multi-fidelity minus plain (negative: the
multi-fidelity search found the better policy), and how many seeds it won or tied.

Every search and evaluation is cached under ``--cache`` (default runs/bench_multifidelity):
a rerun reuses the finished ones (searches resume from their journal), so an interrupted
run continues where it stopped.

    python benchmarks/bench_multifidelity.py --smoke     # tiny settings, a minute or two
    python benchmarks/bench_multifidelity.py --eval-seeds 1000,1001   # 3 seeds: 43 min on an idle 2-core machine

Writes benchmarks/results/bench_multifidelity.json (``--smoke``: bench_multifidelity_smoke.json).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"


def _search(arm: str, preset: str, sets: list[str], seed: int, cache: Path) -> dict:
    """One search (resumed from its journal if it was cut off); its best and its cost."""
    from autosynth.config import load_preset
    from autosynth.io import write_json
    from autosynth.search.driver import run_search

    out = cache / f"{arm}-seed{seed}"
    done = out / "bench.json"
    if done.is_file():
        info = json.loads(done.read_text())
        if info["sets"] == sets:
            return info
        raise SystemExit(f"{out}: cached with other settings ({info['sets']} vs {sets}); use another --cache")
    cfg = load_preset(preset, ["threads=1", "device=cpu", "search.gallery=0", "search.executor=local", *sets])
    resumed = (out / "journal.jsonl").is_file()
    t0 = time.perf_counter()
    res = run_search(cfg, out=out, seed=seed, resume=resumed)
    wall = time.perf_counter() - t0
    recs = [r for r in res.records if r.get("status") == "ok"]
    base = int(cfg["fitness"]["iterations"])
    rungs = cfg["search"].get("rungs")

    def cost(r):  # iterations this record trained (a promotion continues from the rung below)
        if r.get("rung") is None:
            return base
        if r.get("kind") == "promote":
            return int(r["iterations"]) - int(rungs[int(r["rung"]) - 1])
        return int(r["iterations"])

    started = min(r["started"] for r in res.records)
    finished = max(r["finished"] for r in res.records)
    info = {
        "arm": arm, "seed": seed, "sets": sets,
        "best_labels": ",".join(str(int(v)) for v in res.best["labels"]), "best_policy": res.best["policy"],
        "best_search_fitness": res.best["fitness"], "best_rung": res.best.get("rung"),
        "best_iterations": res.best.get("iterations") or base,
        "trials": len(res.records),
        "individuals": sum(r.get("kind") not in ("promote", "reeval") for r in res.records),
        "promotions": sum(r.get("kind") == "promote" for r in res.records),
        "iterations_trained": int(sum(cost(r) for r in recs)),
        "trial_seconds": float(sum(r["seconds"] or 0.0 for r in res.records)),
        "wall_seconds": None if resumed else wall,  # a resumed search's wall time is not one run's
        "journal_span_seconds": _span(started, finished),
        "finished": res.finished,
    }
    write_json(done, info)
    return info


def _span(a: str, b: str) -> float:
    from datetime import datetime

    return (datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds()


def _eval_task(task: dict) -> dict:
    """A long fitness trial of one policy (worker process, one torch thread)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    from autosynth.config import load_preset
    from autosynth.fitness import run_trial

    cfg = load_preset(task["preset"], ["threads=1", "device=cpu", *task["sets"],
                                       f"fitness.iterations={task['iterations']}"])
    t0 = time.perf_counter()
    res = run_trial(task["labels"], None, cfg, task["seed"])
    return {**task, "fitness": float(res["fitness"]), "seconds": time.perf_counter() - t0}


def eval_task(preset: str, sets: list[str], labels: str, seed: int, iterations: int) -> dict:
    """The long evaluation of one policy; its cache key is its content."""
    t = {"preset": preset, "sets": list(sets), "labels": labels, "seed": seed, "iterations": iterations}
    t["key"] = hashlib.sha256(json.dumps(t, sort_keys=True).encode()).hexdigest()[:16]
    return t


def evaluate(tasks: list[dict], cache: Path, workers: int) -> dict[str, dict]:
    """Run the evaluations not yet cached, ``workers`` at a time; key -> record."""
    from autosynth.io import write_json

    (cache / "eval").mkdir(parents=True, exist_ok=True)
    out, todo = {}, {}
    for t in tasks:
        f = cache / "eval" / f"{t['key']}.json"
        if f.is_file():
            out[t["key"]] = json.loads(f.read_text())
        else:
            todo[t["key"]] = t  # two searches with the same best share one evaluation
    print(f"{len(out)} evaluations cached, {len(todo)} to run", flush=True)
    if todo:
        with mp.get_context("spawn").Pool(max(1, min(workers, len(todo)))) as pool:
            for rec in pool.imap_unordered(_eval_task, todo.values()):
                write_json(cache / "eval" / f"{rec['key']}.json", rec)
                out[rec["key"]] = rec
                print(f"  eval {rec['labels']} seed {rec['seed']} at {rec['iterations']} it: "
                      f"fitness {rec['fitness']:.2f} ({rec['seconds']:.0f} s)", flush=True)
    return out


def _interval(d: np.ndarray, n: int = 10000, seed: int = 0) -> list[float]:
    """95% percentile bootstrap interval of the mean of ``d`` (over search seeds)."""
    rng = np.random.default_rng(seed)
    m = d[rng.integers(0, len(d), (n, len(d)))].mean(1)
    return [float(x) for x in np.quantile(m, [0.025, 0.975])]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smoke", action="store_true", help="tiny settings (smoke preset, short trials)")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seeds", default="0,1,2", help="search seeds")
    ap.add_argument("--rungs", default="250,1000", help="multi-fidelity rungs (fitness.iterations)")
    ap.add_argument("--eta", type=int, default=3)
    ap.add_argument("--eval-iterations", type=int, default=8000)
    ap.add_argument("--eval-seeds", default="1000", help="trial seeds of the long evaluation of each best")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=None, help="folder of the searches and evaluations "
                                                  "(default runs/bench_multifidelity[_smoke])")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    if args.smoke:
        preset, name = "smoke", "bench_multifidelity_smoke"
        common = ["fitness.num_shapes=16", "fitness.iterations=20", "search.population=3", "search.trials=6"]
        rungs, eval_it = [10, 40], 60
    else:
        preset, name = args.preset, "bench_multifidelity"
        # the quick fitness of this measurement (2026-12-20): one training, the last D_tgt score
        # (rungs continue one training from its checkpoint, which fitness.repeats > 1 cannot)
        common = ["fitness.repeats=1", "fitness.tail=1", "fitness.holdout=0", "fitness.score=target"]
        rungs, eval_it = [int(r) for r in args.rungs.split(",")], args.eval_iterations
    seeds = [int(s) for s in args.seeds.split(",")]
    eval_seeds = [int(s) for s in args.eval_seeds.split(",")]
    cache = Path(args.cache) if args.cache else ROOT / "runs" / name
    cache.mkdir(parents=True, exist_ok=True)
    arms = {
        # the quick search as it shipped before this measurement (500 iterations; the preset
        # now uses 1000, see docs/results_log.md "Fitness fidelity")
        "plain": [*common, f"search.workers={args.workers}", *([] if args.smoke else ["fitness.iterations=500"])],
        "multifidelity": [*common, f"search.workers={args.workers}", f"search.rungs=[{', '.join(map(str, rungs))}]",
                          f"search.eta={args.eta}"],
    }
    t0 = time.perf_counter()
    searches = {}
    for sd in seeds:
        for arm, sets in arms.items():
            info = _search(arm, preset, sets, sd, cache)
            searches[arm, sd] = info
            print(f"{arm:>14} seed {sd}: best {info['best_labels']} (search fitness {info['best_search_fitness']:.2f}"
                  f" at {info['best_iterations']} it), {info['individuals']} individuals + {info['promotions']} "
                  f"promotions, {info['iterations_trained']} iterations, {info['journal_span_seconds']:.0f} s",
                  flush=True)
    tasks = {(info["best_labels"], es): eval_task(preset, common, info["best_labels"], es, eval_it)
             for info in searches.values() for es in eval_seeds}
    evals = evaluate(list(tasks.values()), cache, args.workers)

    def long_fitness(info):
        return float(np.mean([evals[tasks[info["best_labels"], es]["key"]]["fitness"] for es in eval_seeds]))

    rows = []
    for sd in seeds:
        p, m = searches["plain", sd], searches["multifidelity", sd]
        rows.append({"seed": sd, "plain": {**p, "long_fitness": long_fitness(p)},
                     "multifidelity": {**m, "long_fitness": long_fitness(m)},
                     "difference": long_fitness(m) - long_fitness(p)})
    d = np.array([r["difference"] for r in rows])
    summary = {
        "plain_long_fitness_mean": float(np.mean([r["plain"]["long_fitness"] for r in rows])),
        "multifidelity_long_fitness_mean": float(np.mean([r["multifidelity"]["long_fitness"] for r in rows])),
        "difference_mean": float(d.mean()),
        "difference_ci95": _interval(d) if len(d) > 1 else None,
        "multifidelity_wins_or_ties": int((d <= 0).sum()), "seeds": len(d),
        "iterations_ratio": float(np.mean([r["multifidelity"]["iterations_trained"] / r["plain"]["iterations_trained"]
                                           for r in rows])),
        "wall_ratio": float(np.mean([r["multifidelity"]["journal_span_seconds"] / r["plain"]["journal_span_seconds"]
                                     for r in rows])),
        # the target, read two ways: on average over the search seeds, and on each
        "mean_at_least_as_good": bool(d.mean() <= 0),
        "every_seed_at_least_as_good": bool((d <= 0).all()),
        "search_seconds_total": float(sum(r[a]["journal_span_seconds"] for r in rows for a in ("plain", "multifidelity"))),
        "eval_seconds_total": float(sum(e["seconds"] for e in evals.values())),
    }
    from autosynth.io import provenance, relative_paths, write_json

    out = Path(args.out) if args.out else RESULTS / f"{name}.json"
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run
    write_json(out, relative_paths({
        "preset": preset, "overrides": common, "rungs": rungs, "eta": args.eta, "seeds": seeds,
        "eval_iterations": eval_it, "eval_seeds": eval_seeds, "workers": args.workers, "threads_per_trial": 1,
        "target": "bunny (preset target.path)", "rows": rows, "summary": summary,
        "wall_seconds_this_invocation": time.perf_counter() - t0, "load_average_now": list(os.getloadavg()),
        "machine_limit": matmul_reference(), "provenance": provenance(kind="bench_multifidelity"),
    }))
    print(f"\n{'seed':>4} | {'plain best':>24} {'fit':>6} | {'multi-fidelity best':>24} {'fit':>6} | diff")
    for r in rows:
        print(f"{r['seed']:>4} | {r['plain']['best_labels']:>24} {r['plain']['long_fitness']:6.2f} | "
              f"{r['multifidelity']['best_labels']:>24} {r['multifidelity']['long_fitness']:6.2f} | "
              f"{r['difference']:+.2f}")
    print(json.dumps(summary, indent=1))
    print(f"wrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
