"""Does the cheap fitness rank policies like a longer-trained surrogate?

The surrogate trains with constant-learning-rate Adam and a batch stream fixed by the
trial seed, so iteration t of a long run is the same computation as the end of a
t-iteration trial (tests/fitness/test_trial.py checks it to the last bit). One run of
``--iterations`` (default 8000) per (policy, seed) therefore gives the fitness of every
shorter budget: D_tgt is scored at each of ``--budgets`` along the way
(`autosynth.fitness.run_trial` ``score_at``).

Measured, for a fixed list of policies (`FIXED`, the issue's five) plus seeded random
ones, x ``--seeds``, bunny target, quick-preset surrogate:

* the learning curve of the fitness per (policy, seed) (``fitness_at``) and the seconds a
  trial stopping at each budget takes (``seconds_at``);
* Spearman and Kendall (tau-b) rank correlation of the policies' seed-mean fitness between
  every pair of budgets, with a percentile bootstrap interval over policies;
* seed-to-seed Spearman at each budget (the noise floor of a ranking);
* the ``points`` arm: the same policies with a 1024-point surrogate and target at
  ``--points-budget`` iterations, ranked against the 256-point fitness at that budget and
  at the largest budget.

Trials run ``--workers`` at a time (default 2) in worker processes with one torch thread
each. Each trial's result is written to ``--cache`` (default runs/bench_fidelity/) as
soon as it finishes, and a rerun with the same settings reuses it, so an interrupted run
continues where it stopped. The summary is rewritten after every trial.

    python benchmarks/bench_fidelity.py --smoke            # tiny settings, a minute or two
    python benchmarks/bench_fidelity.py                    # the full run (about an hour here)

Writes benchmarks/results/bench_fidelity.json and bench_fidelity.png (``--smoke``:
bench_fidelity_smoke.*).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import itertools
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"

#: the issue's five policies (labels: rotation, translation, scale, shear xyz, stretch
#: xyz, num_primitives, truncation; 0..8)
FIXED = {
    "searched-demo": "4,8,1,4,7,2,3,6,2,1,8",
    "all-8": "8,8,8,8,8,8,8,8,8,8,8",
    "all-0": "0,0,0,0,0,0,0,0,0,0,0",
    "all-4": "4,4,4,4,4,4,4,4,4,4,4",
    "mixed": "2,5,7,1,3,8,0,6,4,2,5",
}

#: policies left out of ``between_budgets_nontrivial``
TRIVIAL = {"all-0"}


def policies(n_random: int, seed: int = 17) -> dict[str, str]:
    """`FIXED` plus ``n_random`` policies with labels drawn uniformly from 0..8 (seeded)."""
    from autosynth import seeding

    rng = seeding.rng(seed, "bench_fidelity", "policies")
    out = dict(FIXED)
    while len(out) < len(FIXED) + n_random:
        labels = ",".join(str(int(v)) for v in rng.integers(0, 9, size=11))
        if labels not in out.values():
            out[f"random-{len(out) - len(FIXED)}"] = labels
    return out


# ----------------------------------------------------------------------------- trials
def _chain_key(task: dict) -> str:
    """One training run (arm, policy, seed, settings), whatever stage it is in."""
    blob = json.dumps({k: task[k] for k in ("labels", "seed", "sets")}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _task_key(task: dict) -> str:
    return f"{_chain_key(task)}-{task['start']}-{task['end']}"


def _ckpt(cache: Path, task: dict, iteration: int) -> Path:
    return cache / "checkpoints" / f"{_chain_key(task)}-{iteration}.ckpt"


def _run_task(task: dict) -> dict:
    """One stage of a training run in a worker process (one torch thread): iterations
    ``start`` -> ``end``, continued from the checkpoint of ``start`` (bitwise the same
    as one uninterrupted run: tests/fitness/test_trial.py), scoring D_tgt at ``score_at``."""
    os.environ["OMP_NUM_THREADS"] = "1"
    from autosynth.config import load_preset
    from autosynth.fitness import run_trial

    cfg = load_preset(task["preset"], ["threads=1", "device=cpu", *task["sets"], f"fitness.iterations={task['end']}"])
    t0 = time.perf_counter()
    res = run_trial(task["labels"], None, cfg, task["seed"], score_at=task["score_at"],
                    checkpoint=task["checkpoint"], resume=task["resume"])
    assert res["resumed_from"] == task["start"]
    return {
        "arm": task["arm"], "policy": task["policy"], "labels": task["labels"], "seed": task["seed"],
        "sets": task["sets"], "start": task["start"], "end": task["end"],
        "fitness_at": res["fitness_at"], "seconds_at": res["seconds_at"],
        "seconds": time.perf_counter() - t0, "timings": res["timings"], "iters_per_s": res["iters_per_s"],
        "threads": res["threads"], "num_params": res["num_params"],
        "load_average": list(os.getloadavg()),
    }


def merge_stages(records: list[dict]) -> list[dict]:
    """One record per training run: the stages' ``fitness_at`` joined; ``seconds_at``
    made cumulative (a stage's seconds are added to the previous stage's end; each
    continuation also pays the target's loading, about a second)."""
    chains: dict[str, list[dict]] = {}
    for r in records:
        chains.setdefault(_chain_key(r), []).append(r)
    out = []
    for stages in chains.values():
        stages.sort(key=lambda r: r["start"])
        if stages[0]["start"] != 0:
            continue
        m = {k: stages[0][k] for k in ("arm", "policy", "labels", "seed", "sets", "threads", "num_params")}
        m["fitness_at"], m["seconds_at"], m["stages"] = {}, {}, []
        offset, end = 0.0, 0
        for r in stages:
            if r["start"] != end:
                break  # a gap: later stages cannot be joined yet
            m["fitness_at"].update(r["fitness_at"])
            m["seconds_at"].update({k: offset + v for k, v in r["seconds_at"].items()})
            offset = m["seconds_at"][str(r["end"])]
            end = r["end"]
            m["stages"].append({"start": r["start"], "end": r["end"], "seconds": r["seconds"],
                                "iters_per_s": r["iters_per_s"], "load_average": r["load_average"]})
        m["iterations"] = end
        out.append(m)
    return out


def run_tasks(tasks: list[dict], cache: Path, workers: int, on_done) -> list[dict]:
    """Run the tasks not yet in ``cache``, ``workers`` at a time, in list order, a stage
    only once the stage it continues is done; each record is written to
    ``cache/<key>.json`` (atomically) as it finishes and passed to ``on_done``."""
    cache.mkdir(parents=True, exist_ok=True)
    (cache / "checkpoints").mkdir(exist_ok=True)
    done: dict[str, dict] = {}
    todo = []
    for t in tasks:
        f = cache / f"{_task_key(t)}.json"
        if f.is_file():
            done[_task_key(t)] = json.loads(f.read_text())
        else:
            todo.append(t)
    print(f"{len(done)} trials cached, {len(todo)} to run", flush=True)
    on_done(list(done.values()))

    def ready(t) -> bool:
        return t["start"] == 0 or f"{_chain_key(t)}-{t['prev']}-{t['start']}" in done

    def store(t, rec):
        f = cache / f"{_task_key(t)}.json"
        tmp = f.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec, indent=1))
        os.replace(tmp, f)
        done[_task_key(t)] = rec
        if t["resume"]:  # the next stage continues from this one's checkpoint, not the older one
            Path(t["resume"]).unlink(missing_ok=True)
        print(f"[{len(done)}/{len(tasks)}] {t['arm']} {t['policy']} seed {t['seed']} {t['start']}->{t['end']}: "
              f"{rec['seconds']:.0f} s, fitness_at {json.dumps({k: round(v, 2) for k, v in rec['fitness_at'].items()})}",
              flush=True)
        on_done(list(done.values()))

    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited torch thread pools
    with ctx.Pool(max(1, workers)) as pool:  # long-lived workers: torch is imported once each
        running: dict[int, Any] = {}
        while todo or running:
            while len(running) < max(1, workers):
                nxt = next((t for t in todo if ready(t)), None)
                if nxt is None:
                    break
                todo.remove(nxt)
                running[id(nxt)] = (nxt, pool.apply_async(_run_task, (nxt,)))
            if not running:
                raise RuntimeError("no stage can start: a stage's predecessor is missing")
            for k in [k for k, (_, r) in running.items() if r.ready()]:
                t, r = running.pop(k)
                store(t, r.get())
            time.sleep(0.5)
    return list(done.values())


# ----------------------------------------------------------------------------- statistics
def spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def kendall(a, b) -> float:
    from scipy.stats import kendalltau

    return float(kendalltau(a, b).statistic)  # tau-b


def _spearman_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Spearman of each row pair of (B, n) arrays (average ranks for ties)."""
    from scipy.stats import rankdata

    ra, rb = rankdata(a, axis=1), rankdata(b, axis=1)
    ra -= ra.mean(1, keepdims=True)
    rb -= rb.mean(1, keepdims=True)
    den = np.sqrt((ra ** 2).sum(1) * (rb ** 2).sum(1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (ra * rb).sum(1) / den


def _kendall_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Kendall tau-b of each row pair of (B, n) arrays."""
    iu = np.triu_indices(a.shape[1], 1)
    sa = np.sign(a[:, :, None] - a[:, None, :])[:, iu[0], iu[1]]
    sb = np.sign(b[:, :, None] - b[:, None, :])[:, iu[0], iu[1]]
    den = np.sqrt((sa != 0).sum(1) * (sb != 0).sum(1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (sa * sb).sum(1) / den


def bootstrap(a, b, n: int = 4000, seed: int = 0, level: float = 0.95) -> dict[str, list[float]]:
    """Percentile intervals of Spearman and Kendall over policies drawn with replacement
    (resamples with fewer than 4 distinct policies are skipped)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n, len(a)))
    distinct = np.array([len(np.unique(r)) for r in idx])
    idx = idx[distinct >= 4]
    q = [(1 - level) / 2, (1 + level) / 2]
    out = {}
    for name, fn in (("spearman_ci", _spearman_rows), ("kendall_ci", _kendall_rows)):
        v = fn(a[idx], b[idx])
        v = v[np.isfinite(v)]
        out[name] = [float(x) for x in np.quantile(v, q)]
    return out


@functools.cache
def _bootstrap_cached(a: tuple, b: tuple, seed: int) -> dict:
    return bootstrap(a, b, seed=seed)


def correlation(a, b, seed: int) -> dict:
    ci = _bootstrap_cached(tuple(map(float, a)), tuple(map(float, b)), seed)  # the summary is redone per trial
    return {"spearman": spearman(a, b), "spearman_ci": ci["spearman_ci"],
            "kendall": kendall(a, b), "kendall_ci": ci["kendall_ci"]}


def summarise(records: list[dict], names: list[str], seeds: list[int], budgets: list[int],
              points_budget: int | None, min_policies: int = 5) -> dict:
    """Tables and correlations over the runs measured so far. A budget is reported once
    ``min_policies`` policies have reached it with every seed; each correlation is over
    the policies measured at both budgets (``n_policies``)."""
    main = {(r["policy"], r["seed"]): r for r in records if r["arm"] == "main"}
    pts = {(r["policy"], r["seed"]): r for r in records if r["arm"] == "points1024"}
    out: dict = {"complete": {"main_runs": len(main), "points1024_runs": len(pts)}}

    def has(p, b):
        return all((p, s) in main and str(b) in main[p, s]["fitness_at"] for s in seeds)

    avail = {b: [p for p in names if has(p, b)] for b in budgets}
    shown = [b for b in budgets if len(avail[b]) >= min_policies]
    out["policies_at_budget"] = {str(b): avail[b] for b in budgets}
    out["budgets_reported"] = shown
    out["budgets_complete"] = [b for b in budgets if len(avail[b]) == len(names)]
    fit = {p: {str(b): float(np.mean([main[p, s]["fitness_at"][str(b)] for s in seeds]))
               for b in budgets if has(p, b)} for p in names if has(p, budgets[0])}
    out["fitness_mean"] = fit
    out["fitness"] = {p: {str(s): main[p, s]["fitness_at"] for s in seeds} for p in fit}
    out["seconds_per_trial"] = {}
    for b in budgets:
        v = [r["seconds_at"][str(b)] for r in main.values() if str(b) in r["seconds_at"]]
        if v:
            out["seconds_per_trial"][str(b)] = {"mean": float(np.mean(v)), "min": float(np.min(v)),
                                                "max": float(np.max(v)), "runs": len(v)}
    def budget_pairs(keep, seed_base, min_n=0):
        """Correlations of the seed-mean fitness between every pair of reported budgets,
        over the policies in ``keep`` measured at both (pairs with fewer than ``min_n``
        left out)."""
        pairs = {}
        for i, j in itertools.combinations(shown, 2):
            ps = [p for p in avail[i] if p in avail[j] and p in keep]
            if len(ps) >= min_n:
                pairs[f"{i}-{j}"] = {**correlation([fit[p][str(i)] for p in ps], [fit[p][str(j)] for p in ps],
                                                   seed=i * seed_base + j), "n_policies": len(ps)}
        return pairs

    out["between_budgets"] = budget_pairs(names, 100003)
    # all-0 (no augmentation: 11 near-identical unit shapes) is last at every budget and
    # props up every correlation; the ranking among the others is what a search decides
    out["between_budgets_nontrivial"] = {"excluded": sorted(TRIVIAL),
                                         **budget_pairs([p for p in names if p not in TRIVIAL], 100019, min_policies)}
    # the same for each seed alone (a seed may have reached longer budgets than the others)
    out["per_seed"] = {}
    for sd in seeds:
        av = {b: [p for p in names if (p, sd) in main and str(b) in main[p, sd]["fitness_at"]] for b in budgets}
        sh = [b for b in budgets if len(av[b]) >= min_policies]
        tab = {}
        for i, j in itertools.combinations(sh, 2):
            ps = [p for p in av[i] if p in av[j]]
            tab[f"{i}-{j}"] = {**correlation([main[p, sd]["fitness_at"][str(i)] for p in ps],
                                             [main[p, sd]["fitness_at"][str(j)] for p in ps], seed=i * 7 + j + sd),
                               "n_policies": len(ps)}
        out["per_seed"][str(sd)] = {"budgets_reported": sh, "between_budgets": tab,
                                    "policies_at_budget": {str(b): av[b] for b in sh}}
    seed_pairs = list(itertools.combinations(seeds, 2))
    out["seed_to_seed_spearman"] = {
        str(b): {f"{s}-{t}": spearman([main[p, s]["fitness_at"][str(b)] for p in avail[b]],
                                      [main[p, t]["fitness_at"][str(b)] for p in avail[b]])
                 for s, t in seed_pairs} | {"n_policies": len(avail[b])}
        for b in shown}
    if shown:
        # a single seed's ranking against the seed mean at the largest budget reported
        top = shown[-1]
        out["single_seed_vs_largest"] = {
            str(b): {str(s): spearman([main[p, s]["fitness_at"][str(b)] for p in avail[top]],
                                      [fit[p][str(top)] for p in avail[top]]) for s in seeds}
            for b in shown}
    if points_budget is not None:
        pfull = [p for p in names if all((p, s) in pts for s in seeds)]
        out["points1024"] = {
            "budget": points_budget,
            "fitness_mean": {p: float(np.mean([pts[p, s]["fitness_at"][str(points_budget)] for s in seeds]))
                             for p in pfull},
            "seconds_per_trial": (float(np.mean([r["seconds_at"][str(points_budget)] for r in pts.values()]))
                                  if pts else None),
            "n_policies": len(pfull),
        }
        if len(pfull) >= min_policies:
            out["points1024"]["seed_to_seed_spearman"] = {
                f"{s}-{t}": spearman([pts[p, s]["fitness_at"][str(points_budget)] for p in pfull],
                                     [pts[p, t]["fitness_at"][str(points_budget)] for p in pfull])
                for s, t in itertools.combinations(seeds, 2)}
            f1024 = out["points1024"]["fitness_mean"]
            out["points1024"]["vs_256"] = {}
            for b in shown:
                ps = [p for p in pfull if p in avail[b]]
                if len(ps) >= min_policies:
                    out["points1024"]["vs_256"][str(b)] = {
                        **correlation([f1024[p] for p in ps], [fit[p][str(b)] for p in ps], seed=b),
                        "n_policies": len(ps)}
    return out


def choose_budget(summary: dict, threshold: float = 0.8) -> dict | None:
    """The cheapest budget whose seed-mean ranking agrees with the largest budget reported
    (Spearman >= threshold), with the bootstrap interval of that correlation."""
    # the seed-mean table, unless one seed alone reached a longer budget
    tables = [("seed mean", summary.get("budgets_reported") or [], summary.get("between_budgets") or {})]
    tables += [(f"seed {sd}", t["budgets_reported"], t["between_budgets"])
               for sd, t in (summary.get("per_seed") or {}).items()]
    tables = [t for t in tables if len(t[1]) >= 2]
    if not tables:
        return None
    which, shown, pairs = max(tables, key=lambda t: t[1][-1])  # max keeps the first on ties
    top = shown[-1]
    for b in shown[:-1]:
        c = pairs[f"{b}-{top}"]
        if c["spearman"] >= threshold:
            return {"budget": b, "against": top, "ranking": which, "threshold": threshold, **c}
    return {"budget": top, "against": top, "ranking": which, "threshold": threshold,
            "note": "no cheaper budget reaches the threshold"}


# ----------------------------------------------------------------------------- plot
def plot(summary: dict, budgets: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fm = summary.get("fitness_mean", {})
    shown = summary.get("budgets_reported") or []
    if not fm or not shown:
        return
    budgets = [b for b in budgets if b <= shown[-1]]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    cmap = plt.get_cmap("tab20")
    for k, p in enumerate(fm):
        c = cmap(k % 20)
        bs = [b for b in budgets if str(b) in fm[p]]
        axes[0].plot(bs, [fm[p][str(b)] for b in bs], "-o", color=c, label=p, lw=1.8, ms=4)
        for _sd, curve in summary["fitness"][p].items():
            bs_s = [b for b in budgets if str(b) in curve]
            axes[0].plot(bs_s, [curve[str(b)] for b in bs_s], ":", color=c, lw=0.8)
        # rank among the policies measured at each budget: crossings become visible
        rb = [b for b in shown if p in summary["policies_at_budget"][str(b)]]
        ranks = [sorted(summary["policies_at_budget"][str(b)], key=lambda q: fm[q][str(b)]).index(p) + 1
                 for b in rb]
        axes[1].plot(rb, ranks, "-o", color=c, lw=1.5, ms=4)
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xticks(budgets)
        ax.set_xticklabels([str(b) for b in budgets])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("surrogate training iterations")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fitness: Chamfer on D_tgt x1e3 (lower is better)")
    axes[0].set_title("fitness vs iterations (solid: seed mean, dotted: each seed)")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("rank among policies (1 = best)")
    axes[1].invert_yaxis()
    axes[1].set_title("rank of each policy by seed-mean fitness")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smoke", action="store_true", help="tiny settings (smoke preset, 4 policies, 40 iterations)")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--random", type=int, default=5, help="random policies beside the 5 fixed ones")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--budgets", default="250,500,1000,2000,4000,8000",
                    help="iterations at which D_tgt is scored; the last is the length of each run")
    ap.add_argument("--stages", default="500,1000,2000,4000",
                    help="budgets at which each run is checkpointed and queued again: every run "
                         "reaches the first before any goes on to the next (a later stage continues "
                         "from the checkpoint, bitwise the same as one run)")
    ap.add_argument("--points-budget", type=int, default=500,
                    help="budget of the 1024-point arm (0 = skip the arm)")
    ap.add_argument("--points-after", type=int, default=2000,
                    help="the 1024-point arm is queued after the stage ending here")
    ap.add_argument("--lag", type=int, default=1,
                    help="stages the second and later seeds run behind the first (0 = in step)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=None, help="per-trial results folder (default runs/bench_fidelity[_smoke])")
    ap.add_argument("--out", default=None)
    ap.add_argument("--plan", action="store_true", help="print the queue of stages (cached ones included) and exit")
    ap.add_argument("--report", action="store_true", help="write the JSON and plot from the cache, run nothing")
    args = ap.parse_args(argv)

    if args.smoke:
        preset, n_random, budgets, stages, pb, pafter = "smoke", 1, [10, 20, 40], [20], 10, 20
        sets = ["fitness.num_shapes=16"]
        pts_sets = ["surrogate.points=192", "target.points=192"]
        name = "bench_fidelity_smoke"
    else:
        preset, n_random = args.preset, args.random
        budgets = sorted(int(b) for b in args.budgets.split(","))
        stages = sorted(int(b) for b in args.stages.split(",")) if args.stages else []
        pb, pafter = args.points_budget or None, args.points_after
        sets = []
        pts_sets = ["surrogate.points=1024", "target.points=1024"]
        name = "bench_fidelity"
    seeds = [int(s) for s in args.seeds.split(",")]
    pols = policies(n_random)
    top = budgets[-1]
    ends = [b for b in stages if b < top] + [top]
    if any(b not in budgets for b in ends) or (pb and pb not in budgets):
        ap.error("--stages and --points-budget must be among --budgets")
    cache = Path(args.cache) if args.cache else ROOT / "runs" / name
    # stages already measured (possibly with other boundaries) are reused as they are
    cached: dict[tuple[str, int], int] = {}
    for f in cache.glob("*.json") if cache.is_dir() else []:
        key, start, end = f.stem.rsplit("-", 2)
        cached[key, int(start)] = max(int(end), cached.get((key, int(start)), 0))
    order = {p: k for k, p in enumerate(pols)}
    tasks = []

    def priority(end, sd):
        """Queue order of the stage of seed ``sd`` ending at ``end``: every seed up to the
        first stage, then the first seed to ever longer budgets, the others following
        ``--lag`` stages behind (so a longer budget is reached early, on one seed)."""
        k = ends.index(end)
        si = seeds.index(sd)
        return (k if k == 0 or si == 0 else k + args.lag, si)

    def run_tasks_of(arm, run_sets, p, lab, sd, bounds, rank):
        base = {"arm": arm, "policy": p, "labels": lab, "seed": sd, "preset": preset, "sets": run_sets}
        key, start, prev = _chain_key(base), 0, None
        last = bounds[-1]
        while start < last:
            end = cached.get((key, start)) or next(b for b in bounds if b > start)
            t = {**base, "start": start, "end": end, "prev": prev,
                 "score_at": [b for b in budgets if start < b < end]}
            t["checkpoint"] = str(_ckpt(cache, t, end)) if end < last else None
            t["resume"] = str(_ckpt(cache, t, start)) if start else None
            t["_order"] = (rank(end, sd), order[p])
            tasks.append(t)
            prev, start = start, end

    for p, lab in pols.items():
        for sd in seeds:
            run_tasks_of("main", list(sets), p, lab, sd, ends, priority)
            if pb:
                run_tasks_of("points1024", [*sets, *pts_sets], p, lab, sd, [pb],
                             lambda e, sd: (priority(pafter, seeds[-1])[0] + 0.5,))
    tasks.sort(key=lambda t: t.pop("_order"))
    if args.plan:
        for t in tasks:
            cached_t = (cache / f"{_task_key(t)}.json").is_file()
            print(f"{t['arm']:>10} {t['policy']:>14} seed {t['seed']} {t['start']:>5} -> {t['end']:>5}"
                  f" score {t['score_at']}{'  (cached)' if cached_t else ''}")
        return 0
    out = Path(args.out) if args.out else RESULTS / f"{name}.json"
    png = out.with_suffix(".png")
    t_start = time.perf_counter()
    # --report runs nothing: it keeps the wall time of the last run that did
    last_wall = None
    if args.report and out.is_file():
        old = json.loads(out.read_text())
        last_wall = old.get("wall_seconds_last_run")

    from autosynth.io import provenance, relative_paths, write_json

    def write(stage_records):
        records = merge_stages(stage_records)
        summary = summarise(records, list(pols), seeds, budgets, pb)
        from machine_limit import matmul_reference  # the machine's own matmul rate, this run
        res = {
            "preset": preset, "overrides": sets, "points_overrides": pts_sets, "target": "bunny (preset target.path)",
            "policies": pols, "seeds": seeds, "budgets": budgets, "stages": ends, "points_budget": pb,
            "workers": args.workers, "threads_per_trial": 1,
            "trials_total": len(tasks), "wall_seconds_this_invocation": time.perf_counter() - t_start,
            "wall_seconds_last_run": last_wall if args.report else time.perf_counter() - t_start,
            "stage_seconds_total": sum(r["seconds"] for r in stage_records),
            "load_average_now": list(os.getloadavg()),
            **summary,
            "chosen_budget": choose_budget(summary),
            "trials": sorted(records, key=lambda r: (r["arm"], r["policy"], r["seed"])),
            "machine_limit": matmul_reference(), "provenance": provenance(kind="bench_fidelity"),
        }
        write_json(out, relative_paths(res))
        try:
            plot(summary, budgets, png)
        except Exception as e:  # noqa: BLE001 - a plot failure must not lose the numbers
            print(f"plot failed: {e}", file=sys.stderr)
        return res

    if args.report:
        res = write([json.loads(f.read_text()) for f in sorted(cache.glob("*.json"))] if cache.is_dir() else [])
    else:
        res = write(run_tasks(tasks, cache, args.workers, write))
    print(f"\nwrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    for k, v in (res.get("between_budgets") or {}).items():
        print(f"  {k:>11}: spearman {v['spearman']:+.2f} [{v['spearman_ci'][0]:+.2f}, {v['spearman_ci'][1]:+.2f}]"
              f"  kendall {v['kendall']:+.2f} [{v['kendall_ci'][0]:+.2f}, {v['kendall_ci'][1]:+.2f}]")
    print("  seed-to-seed spearman:", json.dumps(res.get("seed_to_seed_spearman")))
    print("  chosen:", json.dumps(res.get("chosen_budget")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
