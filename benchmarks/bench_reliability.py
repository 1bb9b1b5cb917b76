"""Fitness reliability: do policies differ by more than a trial's noise?

For ordinary policies (uniform random draws, extremes such as all-0 refused;
`ordinary_policies`) x ``--seeds`` trial seeds, one quick-preset trial per (policy, seed)
at ``--iterations`` (default: the preset's), one torch thread, run one after another
(seed-major, so that a stopped run still holds every policy at its first seeds). Each
trial also keeps an exponential moving average of its weights (``fitness.ema``,
``--ema``) and scores D_tgt on the way (``--score-at``), so one trial yields several
estimators of the same policy's fitness at no extra training:

* ``last@T``: D_tgt Chamfer of the last weights after T iterations (today's fitness at T);
* ``tail@T``: mean of the last weights' scores at the ``--tail`` score points ending at T;
* ``ema@T``: the averaged weights after T iterations (``fitness.ema``);
* with ``--set fitness.score=relative --set fitness.holdout=N`` the three are the ratio of
  D_tgt's Chamfer to that of N held-out shapes of the policy, and ``tgt_last@T`` /
  ``tgt_tail@T`` the same trials' D_tgt Chamfer (the paper's fitness).

Two regimes are read from the same trials (`benchmarks/reliability.py`):

* **independent**: every trial of a search has its own seed (today's search): the
  one-way ICC(1), and seed-to-seed Spearman between two replicates in which each policy
  got a different seed (averaged over random seed assignments);
* **crn**: common random numbers, every trial of a search uses the search's seed for
  D_syn, initial weights and batches (``fitness.crn: true``; a crn trial under search
  seed g is bitwise the trial with seed g: tests/fitness/test_trial.py): the consistency
  ICC(C,1), and Spearman between the columns of two seeds.

Intervals: F-distribution intervals for the ICCs (Shrout & Fleiss 1979, McGraw & Wong
1996), percentile bootstrap over policies for the Spearman values.

    python benchmarks/bench_reliability.py                 # 6 policies x 3 seeds, resumable (runs/bench_reliability/)
    python benchmarks/bench_reliability.py --report        # statistics from the cache only
    python benchmarks/bench_reliability.py --fidelity      # the same statistics of bench_fidelity.json
    python benchmarks/bench_reliability.py --agreement 4000 --policy-seed S   # quick vs a 4x budget (+ .png)
    python benchmarks/bench_reliability.py --plot-agreement benchmarks/results/bench_reliability_agreement.json
    python benchmarks/bench_reliability.py --seeds 8 --repeats 2,4 --report   # + the mean of r trainings per policy

``--repeats r,...``: what ``fitness.repeats: r`` (the mean of r independent trainings)
would give, read from the same trials: the seeds split at random into groups of r, each
group's mean a replicate (`repeats_splits`; needs >= 2r seeds).

``--agreement LONG``: for each policy and seed one trial at the preset's budget T and one at
LONG iterations (both with the preset's fitness, ``--set`` applied; LONG's tail points are
the preset's ``tail`` / ``tail_every`` ending at LONG, which is what ``--set
fitness.iterations=LONG`` gives a user), then Spearman and Kendall tau-b between the
policies' quick and long fitness (seed means, and per seed), with bootstrap intervals over
policies. With a constant learning rate the quick trial is the first T iterations of the
long one (bitwise, tests/fitness/test_trial.py), so one long trial scored at both tails gives both;
with a decaying schedule the quick trial is its own run on the same D_syn and initial weights.

Writes benchmarks/results/bench_reliability.json (``--fidelity``:
bench_reliability_fidelity.json) and a plot next to it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
sys.path.insert(0, str(Path(__file__).resolve().parent))  # reliability.py, machine_limit.py beside this file


def ordinary_policies(n: int, seed: int) -> dict[str, str]:
    """``n`` distinct uniformly random policies from ``seeding.rng(seed, "ordinary")``,
    without extremes: a policy with 6 or more of its 11 labels at 0, or at 8, is redrawn."""
    from autosynth import seeding
    from autosynth.policy import Policy

    rng = seeding.rng(int(seed), "ordinary")
    out: dict[str, str] = {}
    while len(out) < n:
        p = Policy.random(rng)
        if sum(v == 0 for v in p.labels) >= 6 or sum(v == 8 for v in p.labels) >= 6:
            continue
        if str(p) not in out.values():
            out[f"p{seed}-{len(out)}"] = str(p)
    return out


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "load_average": list(os.getloadavg()),
            "python": platform.python_version(), "platform": platform.platform()}


def ema_step_seconds(preset: str, steps: int = 300) -> float:
    """Seconds one weight-average update (`train_surrogate`'s ``ema``) takes for the
    preset's surrogate, one thread: the per-iteration cost of ``fitness.ema``."""
    import copy

    import torch

    from autosynth.config import load_preset
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec

    torch.set_num_threads(1)
    m = SurrogateAE(SurrogateSpec.from_config(load_preset(preset)["surrogate"]))
    avg = copy.deepcopy(m)
    live = list(m.parameters()) + [b for b in m.buffers() if b.is_floating_point()]
    av = list(avg.parameters()) + [b for b in avg.buffers() if b.is_floating_point()]
    with torch.no_grad():
        t0 = time.perf_counter()
        for _ in range(steps):
            torch._foreach_lerp_(av, [x.detach() for x in live], 0.005)
        return (time.perf_counter() - t0) / steps


def run_one(labels: str, seed: int, args) -> dict:
    from autosynth.config import load_preset
    from autosynth.fitness import run_trial

    # raw scores: tail and crn off whatever the preset says (tail@T is computed from them)
    sets = ["threads=1", "device=cpu", f"fitness.ema={args.ema}", "fitness.tail=1", "fitness.crn=false", *args.set]
    if args.iterations:  # after --set: --agreement's long budget must win over a --set fitness.iterations (the quick one)
        sets.append(f"fitness.iterations={args.iterations}")
    cfg = load_preset(args.preset, sets)
    t0 = time.perf_counter()
    r = run_trial(labels, None, cfg, seed, score_at=args.score_at)
    return {"labels": labels, "seed": seed, "preset": args.preset, "sets": sets,
            "fitness": r["fitness"], "fitness_at": r["fitness_at"], "fitness_last_at": r["fitness_last_at"],
            **{k: r[k] for k in ("fitness_score", "target_at", "holdout_at") if k in r},
            "seconds_at": r["seconds_at"], "seconds": time.perf_counter() - t0, "timings": r["timings"],
            "iters_per_s": r["iters_per_s"], "threads": r["threads"], "load_average": list(os.getloadavg())}


def estimators(rec: dict, tail: int) -> dict[str, float]:
    """Every estimator one trial record gives (see module doc)."""
    last = {int(k): v for k, v in rec["fitness_last_at"].items()}
    ema = {int(k): v for k, v in rec["fitness_at"].items()}
    pts = sorted(last)
    out = {}
    for t in pts:
        out[f"last@{t}"] = last[t]
        out[f"ema@{t}"] = ema[t]
        i = pts.index(t)
        if i + 1 >= tail:
            out[f"tail@{t}"] = float(np.mean([last[u] for u in pts[i + 1 - tail:i + 1]]))
    if rec.get("fitness_score") == "relative" and rec.get("target_at"):
        # the same trials' D_tgt Chamfer (the paper's fitness) beside the ratio: ``tgt_last@T``, ``tgt_tail@T``
        tgt = {int(k): v for k, v in rec["target_at"].items()}
        for i, t in enumerate(pts):
            out[f"tgt_last@{t}"] = tgt[t]
            if i + 1 >= tail:
                out[f"tgt_tail@{t}"] = float(np.mean([tgt[u] for u in pts[i + 1 - tail:i + 1]]))
    return out


def cache_file(cache: Path, args, labels: str, seed: int) -> Path:
    """Where the record of one trial (policy ``labels``, ``seed``, the settings in ``args``) is cached."""
    tag = f"{args.preset}-it{args.iterations}-ema{args.ema}-sa{'_'.join(map(str, args.score_at))}"
    if args.set:
        tag += "-" + "-".join(v.replace("fitness.", "").replace("=", "") for v in args.set)
    return cache / f"{tag}-{labels.replace(',', '')}-s{seed}.json"


def agreement(args, argv) -> int:
    """quick (the preset's budget) against ``args.agreement`` iterations: see module doc."""
    import reliability as rel  # benchmarks/reliability.py
    from scipy.stats import kendalltau

    from autosynth.config import load_preset
    from autosynth.fitness.settings import tail_points

    sets = ["threads=1", "device=cpu", *args.set]
    cfg = load_preset(args.preset, sets)
    fit = cfg["fitness"]
    quick_it, long_it = int(fit["iterations"]), int(args.agreement)
    tail, every = int(fit.get("tail", 1)), int(fit.get("tail_every", 100))
    pts = {b: tail_points(b, tail, every)[1:] for b in (quick_it, long_it)}  # besides b itself
    pols = ordinary_policies(args.policies, args.policy_seed)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    shard, shards = (int(v) for v in args.shard.split("/"))
    # constant rate: the quick trial is the first quick_it iterations of the long one (tested bitwise), so
    # one long trial scored at both tails gives both; otherwise a separate quick trial
    prefix = (fit.get("lr_schedule") or "constant") == "constant"
    budgets = (long_it,) if prefix else (long_it, quick_it)
    score = {long_it: sorted({*pts[long_it], *pts[quick_it], quick_it}) if prefix else sorted(pts[long_it]),
             quick_it: sorted(pts[quick_it])}
    # long trials first, spread over the shards
    jobs = [(s, b, n, lab) for b in budgets for s in range(args.seeds) for n, lab in pols.items()]
    recs: dict[tuple[int, int, str], dict] = {}
    for k, (s, b, name, labels) in enumerate(jobs):
        sub = argparse.Namespace(**{**vars(args), "iterations": b, "score_at": score[b] or [b // 2], "ema": 0.0})
        f = cache_file(cache, sub, labels, s)
        if f.is_file():
            recs[(s, b, name)] = json.loads(f.read_text())
            continue
        if args.report or k % shards != shard:
            continue
        rec = run_one(labels, s, sub)
        tmp = f.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec, indent=1))
        os.replace(tmp, f)
        recs[(s, b, name)] = rec
        print(f"{name} {labels} seed {s} at {b}: {rec['seconds']:.0f} s, load {rec['load_average'][0]:.1f}", flush=True)
    if prefix:
        for (s, _, n), rec in list(recs.items()):
            recs[(s, quick_it, n)] = rec
    seeds = [s for s in range(args.seeds) if all((s, b, n) in recs for n in pols for b in (quick_it, long_it))]
    if not seeds:
        print(f"not complete yet ({len(recs)} of {len(jobs)} trials)")
        return 1

    def value(rec: dict, b: int) -> float:  # the preset's fitness of a b-iteration trial, from its raw scores
        last = {int(t): v for t, v in rec["fitness_last_at"].items()}
        return float(np.mean([last[t] for t in [b, *pts[b]]]))

    names = list(pols)
    q = np.array([[value(recs[(s, quick_it, n)], quick_it) for s in seeds] for n in names])
    lo = np.array([[value(recs[(s, long_it, n)], long_it) for s in seeds] for n in names])
    both = np.concatenate([q, lo], axis=1)
    k = len(seeds)

    def rho(m: np.ndarray) -> float:
        return rel.spearman(m[:, :k].mean(axis=1), m[:, k:].mean(axis=1))

    ci = rel.bootstrap_ci(both, rho, boot=args.boot, seed=0)
    out = {
        "what": f"quick ({quick_it} iterations) vs {long_it} iterations, the same fitness definition "
                f"(tail {tail} every {every}), {len(names)} ordinary policies x seeds {seeds}",
        "preset": args.preset, "sets": args.set, "policy_seed": args.policy_seed, "policies": pols, "seeds": seeds,
        "quick_iterations": quick_it, "long_iterations": long_it,
        "quick": {n: q[i].tolist() for i, n in enumerate(names)}, "long": {n: lo[i].tolist() for i, n in enumerate(names)},
        "spearman_seed_mean": rho(both), "spearman_seed_mean_ci95": list(ci),
        "kendall_seed_mean": float(kendalltau(q.mean(axis=1), lo.mean(axis=1)).statistic),
        "spearman_per_seed": [rel.spearman(q[:, i], lo[:, i]) for i in range(k)],
        "quick_is_prefix_of_long": prefix,
        "seconds_quick": None if prefix else [recs[(s, quick_it, n)]["seconds"] for n in names for s in seeds],
        "seconds_long": [recs[(s, long_it, n)]["seconds"] for n in names for s in seeds],
        "load_average_per_trial": [recs[(s, b, n)]["load_average"] for n in names for s in seeds for b in budgets],
        "machine": machine(), "machine_limit": _limit(),
        "command": "python benchmarks/bench_reliability.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    print(f"Spearman quick vs {long_it} (seed means, {len(names)} policies): {out['spearman_seed_mean']:.3f} "
          f"[{ci[0]:.2f}, {ci[1]:.2f}]; per seed {[round(v, 3) for v in out['spearman_per_seed']]}")
    Path(args.out).write_text(json.dumps(out, indent=1))
    plot_agreement(Path(args.out), Path(args.out).with_suffix(".png"))
    print(f"wrote {args.out} (+ .png)")
    return 0


def plot_agreement(path: Path, out: Path) -> None:
    """One panel per recipe of a gathered agreement JSON (``{"recipes": {name: agreement
    result}}``, or one agreement result): quick against long fitness, seed means, each policy
    labelled, Spearman in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = json.loads(Path(path).read_text())
    recipes = d.get("recipes") or {"": d}
    cols = min(3, len(recipes))
    rows = -(-len(recipes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.flat[len(recipes):]:
        ax.set_visible(False)
    for ax, (name, r) in zip(axes.flat, recipes.items()):
        q = np.array([np.mean(v) for v in r["quick"].values()])
        lo = np.array([np.mean(v) for v in r["long"].values()])
        ax.scatter(q, lo, color="tab:blue")
        for x, y, lab in zip(q, lo, r["quick"]):
            ax.annotate(lab.split("-")[-1], (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(f"quick fitness ({r['quick_iterations']} it)")
        ax.set_ylabel(f"fitness at {r['long_iterations']} it")
        ax.set_title(f"{r.get('recipe', name)}\nSpearman {r['spearman_seed_mean']:.2f}", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _limit() -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run

    return matmul_reference()


def repeats_splits(x: np.ndarray, r: int, draws: int = 200, boot: int = 300, seed: int = 0) -> dict:
    """Reliability of the mean of ``r`` independent trainings per policy (``fitness.repeats:
    r``) from x (policies, seeds): the seeds split at random into groups of r (``draws``
    splits), each group's mean a replicate; ICC(1) of the replicates and the Spearman
    between two replicates (mean over group pairs and splits); percentile bootstrap over
    policies for the Spearman (``boot`` draws of 20 splits each)."""
    import itertools

    import reliability as rel  # benchmarks/reliability.py

    rng = np.random.default_rng(seed)

    def stats(m: np.ndarray, n: int, with_icc: bool) -> tuple[float, float]:
        g = m.shape[1] // r
        iccs, rhos = [], []
        for _ in range(n):
            groups = rng.permutation(m.shape[1])[: g * r].reshape(g, r)
            reps = np.stack([m[:, grp].mean(axis=1) for grp in groups], axis=1)
            if with_icc:
                iccs.append(rel.icc1(reps)["icc"])
            rhos.append(np.mean([rel.spearman(reps[:, a], reps[:, b]) for a, b in itertools.combinations(range(g), 2)]))
        return float(np.mean(iccs)) if with_icc else float("nan"), float(np.mean(rhos))

    icc, rho = stats(x, draws, True)
    vals = []
    for _ in range(boot):
        idx = rng.integers(0, len(x), len(x))
        if len(set(idx.tolist())) >= 3:
            vals.append(stats(x[idx], 20, False)[1])
    return {"repeats": r, "icc1": icc, "spearman": rho, "spearman_ci95": [float(v) for v in np.percentile(vals, [2.5, 97.5])],
            "splits": draws}


def summarise(matrix: dict[str, np.ndarray], names: list[str], boot: int, seed: int) -> dict:
    import reliability as rel  # benchmarks/reliability.py

    out = {}
    for est, x in matrix.items():
        out[est] = rel.report(x, boot=boot, seed=seed)
    return out


def table(summary: dict, seconds: dict | None = None) -> str:
    rows = ["| estimator | ICC(1) independent seeds [95% CI] | seed-to-seed Spearman, independent [95% CI] | "
            "ICC(C,1) crn [95% CI] | seed-to-seed Spearman, crn [95% CI] |",
            "|---|---|---|---|---|"]

    def f(v, ci):
        return f"{v:+.2f} [{ci[0]:+.2f}, {ci[1]:+.2f}]"

    for est, s in summary.items():
        rows.append(f"| {est} | {f(s['icc1'], s['icc1_ci'])} | {f(s['spearman_independent'], s['spearman_independent_ci'])} | "
                    f"{f(s['icc_c1'], s['icc_c1_ci'])} | {f(s['spearman_crn'], s['spearman_crn_ci'])} |")
    return "\n".join(rows)


def plot(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary)
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.45 * len(names) + 1.8), sharey=True)
    y = np.arange(len(names))
    for ax, (k1, k2, lab) in zip(axes, [("icc1", "icc_c1", "ICC"), ("spearman_independent", "spearman_crn", "seed-to-seed Spearman")]):
        for dy, key, col, name in [(-0.15, k1, "tab:red", "independent seeds"), (0.15, k2, "tab:blue", "crn")]:
            v = np.array([summary[n][key] for n in names])
            ci = np.array([summary[n][key + "_ci"] for n in names])
            ax.errorbar(v, y + dy, xerr=[v - ci[:, 0], ci[:, 1] - v], fmt="o", color=col, label=name, capsize=2)
        ax.axvline(0.9, color="grey", ls=":")
        ax.set_xlim(-1, 1)
        ax.set_xlabel(lab)
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_yticks(y, names)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fidelity_report(args) -> None:
    """The statistics of the existing bench_fidelity.json (10 policies x 2 seeds, the same
    seed for every policy: crossed) per budget, with and without all-0."""
    d = json.loads((RESULTS / "bench_fidelity.json").read_text())
    seeds = [str(s) for s in d["seeds"]]
    out = {"source": "benchmarks/results/bench_fidelity.json", "seeds": d["seeds"], "budgets": {}}
    import reliability as rel  # benchmarks/reliability.py

    for excl, key in [((), "all_policies"), (("all-0",), "without_all-0")]:
        names = [p for p in d["policies"] if p not in excl]
        summ = {}
        for b in d["budgets"]:
            x = np.array([[d["fitness"][p][s][str(b)] for s in seeds] for p in names])
            summ[f"last@{b}"] = rel.report(x, boot=args.boot, seed=0)
        out["budgets"][key] = {"policies": names, "summary": summ}
        print(f"\nbench_fidelity.json, {key} ({len(names)} policies x {len(seeds)} seeds)")
        print(table(summ))
    out["machine_now"] = machine()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_reliability_fidelity.json").write_text(json.dumps(out, indent=1))
    plot(out["budgets"]["without_all-0"]["summary"], RESULTS / "bench_reliability_fidelity.png",
         "bench_fidelity.json without all-0: 9 policies x 2 seeds")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--policies", type=int, default=6)
    ap.add_argument("--policy-seed", type=int, default=28)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=0, help="0: the preset's fitness.iterations")
    ap.add_argument("--ema", type=float, default=0.995)
    ap.add_argument("--score-at", type=lambda s: [int(v) for v in s.split(",")], default=[250, 500, 600, 700, 800, 900])
    ap.add_argument("--tail", type=int, default=5, help="score points averaged by tail@T")
    ap.add_argument("--repeats", type=lambda v: [int(x) for x in v.split(",")], default=[],
                    help="also the mean of r trainings per policy, e.g. 2,4 (needs >= 2r seeds; from the same trials)")
    ap.add_argument("--boot", type=int, default=4000)
    ap.add_argument("--budget-s", type=float, default=0, help="stop starting trials after this many seconds (0 = none)")
    ap.add_argument("--cache", default=str(ROOT / "runs" / "bench_reliability"))
    ap.add_argument("--report", action="store_true", help="statistics from the cache only")
    ap.add_argument("--fidelity", action="store_true", help="statistics of bench_fidelity.json only")
    ap.add_argument("--out", default=str(RESULTS / "bench_reliability.json"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override for every trial (e.g. fitness.lr_schedule=cosine); part of the cache key")
    ap.add_argument("--agreement", type=int, default=0, metavar="LONG",
                    help="quick vs LONG iterations on --policies fresh policies (see module doc)")
    ap.add_argument("--plot-agreement", metavar="JSON", help="draw the panels of an agreement JSON next to it, then stop")
    ap.add_argument("--shard", default="0/1", metavar="I/N",
                    help="run only the trials k with k %% N == I (N processes side by side share one cache)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.fidelity:
        fidelity_report(args)
        return 0
    if args.plot_agreement:
        plot_agreement(Path(args.plot_agreement), Path(args.plot_agreement).with_suffix(".png"))
        return 0
    if args.agreement:
        return agreement(args, argv)
    import reliability as rel  # benchmarks/reliability.py

    pols = ordinary_policies(args.policies, args.policy_seed)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    shard, shards = (int(v) for v in args.shard.split("/"))
    t0 = time.perf_counter()
    recs: dict[tuple[str, int], dict] = {}
    jobs = [(s, name, labels) for s in range(args.seeds) for name, labels in pols.items()]
    for k, (s, name, labels) in enumerate(jobs):
        f = cache_file(cache, args, labels, s)
        if f.is_file():
            recs[(name, s)] = json.loads(f.read_text())
            continue
        if args.report or k % shards != shard or (args.budget_s and time.perf_counter() - t0 > args.budget_s):
            continue
        rec = run_one(labels, s, args)
        tmp = f.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec, indent=1))
        os.replace(tmp, f)
        recs[(name, s)] = rec
        print(f"{name} {labels} seed {s}: last {rec['fitness_last_at'][max(rec['fitness_last_at'], key=int)]:.3f} "
              f"ema {rec['fitness']:.3f}, {rec['seconds']:.0f} s, load {rec['load_average'][0]:.1f}", flush=True)
    # policies with every seed (a stopped run: the complete ones only)
    seeds = [s for s in range(args.seeds) if all((n, s) in recs for n in pols)]
    names = [n for n in pols if all((n, s) in recs for s in seeds)]
    if len(seeds) < 2 or len(names) < 3:
        print(f"not enough complete trials yet ({len(recs)}): need >= 3 policies x >= 2 seeds")
        return 1
    est = [e for e in estimators(recs[(names[0], seeds[0])], args.tail)
           if args.ema or not e.startswith("ema@")]  # without averaging, ema@T is last@T
    matrix = {e: np.array([[estimators(recs[(n, s)], args.tail)[e] for s in seeds] for n in names]) for e in est}
    order = sorted(matrix, key=lambda e: (e.split("@")[0] != "last", e.split("@")[0], int(e.split("@")[1])))
    summary = summarise({e: matrix[e] for e in order}, names, args.boot, 0)
    # fitness.repeats = 2: the mean of two trials of independent seeds; seeds paired (0, 1), (2, 3), ...
    top = max(int(e.split("@")[1]) for e in order)
    if len(seeds) >= 4:
        for e in (f"last@{top}", f"tail@{top}"):
            pairs = matrix[e][:, : 2 * (len(seeds) // 2)].reshape(len(names), -1, 2).mean(axis=2)
            summary[f"repeats2 {e}"] = rel.report(pairs, boot=args.boot, seed=0)
            matrix[f"repeats2 {e}"] = pairs
            order.append(f"repeats2 {e}")
    secs = {str(t): float(np.mean([recs[(n, s)]["seconds_at"][str(t)] for n in names for s in seeds]))
            for t in [*args.score_at, max(int(k) for k in recs[(names[0], seeds[0])]["seconds_at"])]}
    print(table(summary))
    print("seconds to reach T (mean over trials, scoring on the way excluded):", {k: round(v, 1) for k, v in secs.items()})
    splits = {}
    for r in args.repeats:  # the mean of r trainings (fitness.repeats: r), every way of grouping the seeds
        if len(seeds) // r < 2:
            continue
        for e in order:
            if e.startswith("tail@") or e == f"last@{top}":
                res = repeats_splits(matrix[e], r, boot=min(args.boot, 200))
                res["seconds"] = r * secs[e.split("@")[1]]
                splits[f"r{r} {e}"] = res
                print(f"fitness.repeats {r}, {e}: {res['seconds']:.0f} s, ICC(1) of the mean {res['icc1']:.3f}, "
                      f"seed-to-seed Spearman {res['spearman']:.3f} [{res['spearman_ci95'][0]:.2f}, {res['spearman_ci95'][1]:.2f}]")
    out = {
        "preset": args.preset, "iterations": args.iterations or None, "ema": args.ema, "score_at": args.score_at,
        "sets": args.set,
        "tail": args.tail, "policy_seed": args.policy_seed, "policies": {n: pols[n] for n in names},
        "seeds": seeds, "trials": len(names) * len(seeds), "summary": summary,
        "fitness": {e: {n: matrix[e][i].tolist() for i, n in enumerate(names)} for e in order},
        "repeats_splits": splits,
        "seconds_at_mean": secs,
        "trial_seconds": [recs[(n, s)]["seconds"] for n in names for s in seeds],
        "timings_mean": {k: float(np.mean([recs[(n, s)]["timings"][k] for n in names for s in seeds]))
                         for k in recs[(names[0], seeds[0])]["timings"]},
        "load_average_per_trial": [recs[(n, s)]["load_average"] for n in names for s in seeds],
        "ema_step_seconds": ema_step_seconds(args.preset),
        # D_tgt scored on the way (last weights and average): seconds per score point
        "scoring_seconds_per_point": float(np.mean([
            (recs[(n, s)]["seconds"] - recs[(n, s)]["seconds_at"][max(recs[(n, s)]["seconds_at"], key=int)])
            / len(args.score_at) for n in names for s in seeds])),
        "machine": machine(), "machine_limit": _limit(), "bootstrap": args.boot,
        "command": "python benchmarks/bench_reliability.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    Path(args.out).write_text(json.dumps(out, indent=1))
    plot(summary, Path(args.out).with_suffix(".png"),
         f"{len(names)} ordinary policies x {len(seeds)} seeds, {args.preset} preset")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
