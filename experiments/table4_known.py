"""Table 4 for new fitness definitions, on training sets whose accuracy is already measured.

`table4_fitness.py` trains and evaluates every set; this script instead reads each set's
policy and registration accuracy (mean over its training seeds) from a results JSON that
`table4_fitness.py` wrote (``--accuracy experiments/results/table4_fitness.json``), runs
the fitness trials of each ``--variant`` on those policies (cached in OUT/fitness, the
same cache files and trial function as `table4_fitness.py`), and reports per definition,
dataset and metric the Spearman correlation of fitness with accuracy over the sets. With
only the per-set means at hand, its 95% interval resamples the *sets* (with replacement;
draws with a tie-only resample are dropped) and p(order) is the exact permutation test:
instance- and seed-level resampling needs the evaluation reports (`table4_fitness.py`).

Definitions: every `table4_fitness.ALL_VARIANTS` entry, ``holdout`` (the target-free control,
read from the ``relative`` trials' ``fitness_holdout``), and ``registration@100`` /
``registration@200`` (the registration trials' value after 100 / 200 of their 300 steps).

    python experiments/table4_known.py --accuracy experiments/results/table4_fitness.json \\
        --out runs/t4known --fitness-seeds 2 --workers 2 [--key table4_known]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _common import PERMUTATION_DRAWS, machine, machine_line, md_table, save_json, spearman, spearman_permutation_p, write_section  # noqa: E402
from machine_limit import describe, matmul_reference  # noqa: E402
from table4_fitness import ALL_VARIANTS as VARIANTS
from table4_fitness import DERIVED, REGISTRATION_AT, fitness_trials  # noqa: E402

METRICS = ("R@10deg", "AR")


def set_bootstrap(x, y, n: int, seed: int) -> tuple[float, list[float], int]:
    """(rho, 95% interval over resampled sets, draws kept): Spearman of x and y with the sets
    resampled with replacement; a draw whose x or y is constant has no rank order and is dropped."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    rng = np.random.default_rng(seed)
    rhos = []
    for _ in range(n):
        idx = rng.integers(0, len(x), len(x))
        if np.ptp(x[idx]) == 0 or np.ptp(y[idx]) == 0:
            continue
        rhos.append(spearman(x[idx], y[idx]))
    rhos = np.asarray(rhos)
    rhos = rhos[np.isfinite(rhos)]
    ci = [float(np.quantile(rhos, 0.025)), float(np.quantile(rhos, 0.975))] if len(rhos) else [float("nan")] * 2
    return float(spearman(x, y)), ci, int(len(rhos))


def correlations(values: dict[str, dict[str, float]], names: list[str], datasets: dict, draws: int
                 ) -> tuple[dict, list[list]]:
    """Per dataset, metric and definition of ``values`` ({definition: {set: value}}): the Spearman
    rho with the sets' accuracy (``datasets`` as `pool` gives them), its interval over resampled
    sets (`set_bootstrap`) and the permutation p; and the table rows (definition, dataset,
    metric, "rho [interval]", p)."""
    out: dict = {}
    rows: list[list] = []
    for ds, dsv in datasets.items():
        out[ds] = {}
        for metric in METRICS:
            acc = dsv["metrics"][metric]["accuracy"]
            out[ds][metric] = {}
            for d, per_set in values.items():
                x, y = [per_set[n] for n in names], [acc[n] for n in names]
                rho, ci, kept = set_bootstrap(x, y, draws, seed=0)
                p = spearman_permutation_p(x, y)
                out[ds][metric][d] = {"rho": rho, "ci": ci, "draws": kept, "p_permutation": p}
                rows.append([d, ds, metric, f"{rho:+.2f} [{ci[0]:+.2f}, {ci[1]:+.2f}]", f"{p:.3f}"])
    return out, rows


def pool(docs: list[dict]) -> dict:
    """One accuracy document from several (`table4_fitness.py` results): their sets side by
    side; the same preset and datasets required, a set name may appear once."""
    out = {"preset": docs[0]["preset"], "policies": {}, "fitness": {}, "datasets": {}}
    for d in docs:
        if d["preset"] != out["preset"]:
            raise SystemExit(f"--accuracy files of two presets ({out['preset']}, {d['preset']})")
        clash = set(d["policies"]) & set(out["policies"])
        if clash:
            raise SystemExit(f"--accuracy files share set names {sorted(clash)}")
        out["policies"].update(d["policies"])
        for v, f in (d.get("fitness") or {}).items():
            out["fitness"].setdefault(v, {}).update(f)
        for ds, dsv in d["datasets"].items():
            for metric, mv in dsv["metrics"].items():
                out["datasets"].setdefault(ds, {"metrics": {}})["metrics"].setdefault(metric, {"accuracy": {}})[
                    "accuracy"].update(mv["accuracy"])
    if len(docs) > 1:
        names = set(out["policies"])
        out["fitness"] = {v: f for v, f in out["fitness"].items() if set(f) == names}  # only definitions every file has
        for ds, dsv in list(out["datasets"].items()):
            if any(set(mv["accuracy"]) != names for mv in dsv["metrics"].values()):
                raise SystemExit(f"dataset {ds}: not every --accuracy file measured it")
    return out


def values(recs: dict, variant: str, names: list[str], seeds: int) -> dict[str, float] | None:
    """Each set's fitness under ``variant`` (mean over the fitness seeds), None if not measured."""
    base, field, at = variant, "fitness", None
    if variant in DERIVED:
        base, field = DERIVED[variant]
    if "@" in variant:
        base, at = variant.split("@")
    out = {}
    for n in names:
        vals = []
        for s in range(seeds):
            r = recs.get((base, n, s))
            if r is None:
                return None
            v = r["fitness_at"][at] if at else r.get(field)
            if v is None:
                return None
            vals.append(float(v))
        out[n] = float(np.mean(vals))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--accuracy", required=True, type=Path, action="append",
                    help="a results JSON written by table4_fitness.py (repeat to pool the sets of several)")
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="trials to run (default: all)")
    ap.add_argument("--fitness-seeds", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True, type=Path, help="folder of the cached fitness trials")
    ap.add_argument("--draws", type=int, default=4000)
    ap.add_argument("--key", default="table4_known")
    args = ap.parse_args(argv)
    acc_doc = pool([json.loads(p.read_text()) for p in args.accuracy])
    pols, preset = acc_doc["policies"], acc_doc["preset"]
    names = list(pols)
    variants = args.variant or list(VARIANTS)
    m = machine()
    limit_start = matmul_reference()
    t0 = time.perf_counter()
    recs = fitness_trials(args.out / "fitness", preset, pols, variants, args.fitness_seeds, args.workers)
    defs = [*variants, *[d for d, (b, _) in DERIVED.items() if b in variants],
            *[f"registration@{t}" for t in REGISTRATION_AT if "registration" in variants]]
    fitness = {d: values(recs, d, names, args.fitness_seeds) for d in defs}
    fitness = {d: f for d, f in fitness.items() if f is not None}
    for v, f in (acc_doc.get("fitness") or {}).items():  # definitions measured with the accuracy, not rerun here
        if v not in fitness:
            fitness[v] = {n: float(f[n]) for n in names}
    defs = list(fitness)
    seconds = {v: float(np.mean([recs[(v, n, s)]["seconds"] for n in names for s in range(args.fitness_seeds)]))
               for v in variants}
    # seed-to-seed agreement of each definition over the sets (2 fitness seeds: Spearman of seed 0 with seed 1)
    agreement = {}
    if args.fitness_seeds >= 2:
        for d in defs:
            per = [values({(k[0], k[1], 0): r for k, r in recs.items() if k[2] == s}, d, names, 1) for s in (0, 1)]
            if None not in per:  # a definition read from the accuracy file has no trials here
                agreement[d] = float(spearman([per[0][n] for n in names], [per[1][n] for n in names]))
    res = {"machine": m, "preset": preset, "accuracy_from": [str(p) for p in args.accuracy], "policies": pols,
           "variants": {v: VARIANTS[v] for v in variants}, "derived": {k: list(v) for k, v in DERIVED.items()},
           "fitness_seeds": args.fitness_seeds, "fitness": fitness, "seconds_per_trial": seconds,
           "seed_agreement": agreement,
           "fitness_per_seed": {f"{k[0]}|{k[1]}|{k[2]}": {"fitness": r["fitness"], "fitness_at": r.get("fitness_at"),
                                                          "fitness_target": r.get("fitness_target"),
                                                          "fitness_holdout": r.get("fitness_holdout"),
                                                          "registration": r.get("registration"),
                                                          "seconds": r["seconds"]} for k, r in sorted(recs.items())},
           "datasets": {}}
    table = {n: [n, pols[n], *[fitness[d][n] for d in defs],
                 *[dsv["metrics"][mt]["accuracy"][n] for dsv in acc_doc["datasets"].values() for mt in METRICS]]
             for n in names}
    res["datasets"], rho_rows = correlations({d: fitness[d] for d in defs}, names, acc_doc["datasets"], args.draws)
    res["seconds"] = time.perf_counter() - t0
    res["machine_limit"] = {"start": limit_start, "end": matmul_reference()}
    cmd = "python experiments/table4_known.py " + " ".join(argv if argv is not None else sys.argv[1:])
    head = ["training set", "policy", *[f"fitness: {d}" for d in defs],
            *[f"{ds} {mt}" for ds in acc_doc["datasets"] for mt in METRICS]]
    lines = [f"## Table 4 for every fitness definition, on the {len(names)} sets with measured accuracy", "",
             f"Measured on {machine_line(m)}; {describe(limit_start)} at the start, "
             f"{describe(res['machine_limit']['end'])} at the end (trials cached from earlier runs keep their own "
             "seconds). Command:", "", "```", cmd, "```", "",
             f"Accuracy: {', '.join(f'`{p}`' for p in args.accuracy)} (`cpu` preset networks, mean over their training seeds). Fitness: mean "
             f"of {args.fitness_seeds} trials (seeds 0-{args.fitness_seeds - 1}); "
             + "; ".join(f"`{v}`: " + " ".join(VARIANTS[v]) for v in variants)
             + "; `holdout` = the held-out Chamfer alone from the `relative` trials (target-free control); "
             + "`registration@T` = the registration trial after T steps; a definition not run here is read from the "
             "accuracy file (its trials of that day).", "",
             md_table(head, [table[n] for n in names]), "",
             "Spearman correlation over the sets (lower fitness should mean better registration: rho < 0); interval: "
             "the sets resampled with replacement; p(order): the permutation test, one-sided (rho <= observed; exact up "
             f"to 9 sets, else {PERMUTATION_DRAWS:,} seeded orderings).",
             "", md_table(["fitness", "dataset", "metric", "Spearman rho [95% interval over sets]", "p (order)"], rho_rows),
             "", "Seed-to-seed agreement over the sets (Spearman of fitness seed 0 with seed 1) and seconds per trial "
             "(one thread, two trials side by side):", "",
             md_table(["fitness", "seed 0 vs 1", "s / trial"],
                      [[d, agreement.get(d), seconds.get(d.split("@")[0], seconds.get(DERIVED.get(d, (d,))[0]))]
                       for d in defs])]
    save_json(args.key, res)
    write_section(args.key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
