"""Table 4 with two fitness definitions: which one follows registration accuracy?

For training sets given as policies (``--row NAME=LABELS``) with trained networks
(``--run NAME=RUN_FOLDER``, repeated for training seeds), every set gets

* its fitness under each ``--variant`` (default: ``target``, the surrogate's D_tgt Chamfer
  x 10^3 averaged over the scores at 600-1000 of a 1000-iteration trial, the fitness the
  presets had until 2026-12-24; ``relative``, the mean of two 500-iteration trainings of the
  ratio of D_tgt's Chamfer to that of 128 held-out shapes of the policy, averaged over the
  scores at 300-500), each the mean of ``--fitness-seeds`` trials run by
  `autosynth.fitness.run_trial` (seeds 0, 1, ...; one thread each, ``--workers`` at a time;
  cached in OUT/fitness);
* its registration accuracy (R@10deg, AR) on the same rendered instances of each dataset,
  from `autosynth evaluate` reports (OUT/eval_DS_LABEL, as experiments/ladder.py writes
  them: an existing report is reused), mean over training seeds and instances;

and per variant, dataset and metric the Spearman correlation of fitness with accuracy over
the sets (lower fitness should mean better registration: rho < 0) with a 95% bootstrap
interval (instances resampled, shared by all sets; training seeds resampled per set),
p(bootstrap) = the fraction of draws with rho >= 0, and p(order) = the exact permutation
test over the orderings of the sets (`experiments/_common.spearman_bootstrap`).

    python experiments/table4_fitness.py --bop-root BOP --out runs/ladder \\
        --row searched=4,8,1,4,7,2,3,6,2,1,8 --run searched=RUNS/m_s0 --run searched=RUNS/m_s1 ... \\
        --fitness-seeds 2 [--key table4_fitness]

Writes the KEY section of docs/results_log.md and experiments/results/KEY.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import PERMUTATION_DRAWS, machine, machine_line, md_table, run_cli, save_json, spearman_bootstrap, write_section  # noqa: E402
from ladder import _rows as ladder_rows  # noqa: E402
from ladder import _score  # noqa: E402

#: the fitness definitions compared (``--set`` overrides of the preset, applied after threads/device)
VARIANTS = {
    "target": ["fitness.iterations=1000", "fitness.tail=5", "fitness.tail_every=100", "fitness.repeats=1",
               "fitness.holdout=0", "fitness.score=target"],
    "relative": ["fitness.iterations=500", "fitness.tail=3", "fitness.tail_every=100", "fitness.repeats=2",
                 "fitness.holdout=128", "fitness.score=relative"],
}
#: the fitness definitions read from another definition's trials: the held-out shapes' Chamfer alone (the
#: target-free control) is measured by every ``relative`` trial at the same scores (``fitness_holdout``)
DERIVED = {"holdout": ("relative", "fitness_holdout")}
#: eq. 1 (``fitness.score: registration``): the preset's learned metric trained on D_syn(P), scored on 128 views of
#: the target; the trial also reports its value after 100 and 200 steps (``fitness_at``)
#: (run only when asked for with --variant: each trial trains a registration network)
EXTRA_VARIANTS = {"registration": ["fitness.score=registration", "fitness.iterations=300", "fitness.num_shapes=256",
                                   "fitness.tail=1", "fitness.repeats=1", "fitness.registration.views=128"]}
ALL_VARIANTS = {**VARIANTS, **EXTRA_VARIANTS}
REGISTRATION_AT = (100, 200)
METRICS = ("R@10deg", "AR")


def _trial(job: tuple[str, str, list[str], int, str]) -> dict:
    """One fitness trial (a worker process): the record's fitness, seconds and labels."""
    preset, labels, sets, seed, path = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from autosynth.config import load_preset
    from autosynth.fitness import run_trial

    cfg = load_preset(preset, ["threads=1", "device=cpu", *sets])
    score_at = REGISTRATION_AT if "fitness.score=registration" in sets else ()
    r = run_trial(labels, None, cfg, seed, score_at=score_at)
    rec = {"labels": labels, "seed": seed, "sets": sets, "fitness": r["fitness"],
           "fitness_target": r.get("fitness_target"), "fitness_holdout": r.get("fitness_holdout"),
           "fitness_at": r.get("fitness_at"), "seconds_at": r.get("seconds_at"),
           "registration": r.get("registration"), "seconds": r["seconds"]}
    tmp = Path(path).with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    os.replace(tmp, path)
    return rec


def fitness_trials(fit_dir: Path, preset: str, pols: dict[str, str], variants: list[str], seeds: int,
                   workers: int) -> dict[tuple[str, str, int], dict]:
    """``{(variant, set, seed): trial record}``: each read from its cache file in ``fit_dir``
    or run (``workers`` side by side) and cached there."""
    fit_dir.mkdir(parents=True, exist_ok=True)
    jobs, recs = [], {}
    for v in variants:
        for name, labels in pols.items():
            for s in range(seeds):
                path = fit_dir / f"{preset}-{v}-{labels.replace(',', '')}-s{s}.json"
                if path.is_file():
                    recs[(v, name, s)] = json.loads(path.read_text())
                else:
                    jobs.append(((v, name, s), (preset, labels, ALL_VARIANTS[v], s, str(path))))
    if jobs:
        with ProcessPoolExecutor(max(1, workers)) as ex:
            for (key, _), rec in zip(jobs, ex.map(_trial, [j for _, j in jobs])):
                recs[key] = rec
                print(f"fitness {key[0]} {key[1]} seed {key[2]}: {rec['fitness']:.4f} ({rec['seconds']:.0f} s)", flush=True)
    return recs


def _rows(rep: Path, label: str) -> dict[tuple, dict]:
    """The instances of method ``label`` in an evaluation report (`ladder._rows`), refused when absent."""
    rows = ladder_rows(rep).get(label)
    if not rows:
        raise SystemExit(f"{rep / 'instances.csv'}: no rows of method {label!r}")
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop-root", required=True, type=Path)
    ap.add_argument("--datasets", nargs="+", default=["lmo", "tudl"])
    ap.add_argument("--row", action="append", required=True, help="NAME=LABELS: a training set's policy")
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_FOLDER (repeat a name for seeds)")
    ap.add_argument("--variant", action="append", choices=sorted(ALL_VARIANTS),
                    help=f"fitness definitions (default: {', '.join(VARIANTS)})")
    ap.add_argument("--fitness-seeds", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="fitness trials side by side")
    ap.add_argument("--out", required=True, type=Path, help="folder of the evaluation reports and fitness trials")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--draws", type=int, default=4000)
    ap.add_argument("--key", default="table4_fitness", help="docs/results_log.md section and results JSON name")
    ap.add_argument("--title", default="Table 4 with the relative fitness: surrogate value vs registration accuracy",
                    help="the docs/results_log.md section's heading")
    ap.add_argument("--command", default=None, help="the command line to quote in the docs (default: this one)")
    args = ap.parse_args(argv)
    from autosynth.eval.estimates import method_label
    from autosynth.policy import Policy

    pols = {}
    for item in args.row:
        name, _, labels = item.partition("=")
        pols[name] = str(Policy.from_labels(labels))
    runs: dict[str, list[Path]] = {}
    for item in args.run:
        name, _, path = item.partition("=")
        if name not in pols or not (Path(path) / "metrics.json").is_file():
            raise SystemExit(f"--run {item!r}: expected NAME=RUN_FOLDER of a finished training run, NAME one of {sorted(pols)}")
        runs.setdefault(name, []).append(Path(path))
    missing = sorted(set(pols) - set(runs))
    if missing or len(pols) < 3:
        raise SystemExit(f"every --row needs a --run and at least 3 sets are needed (missing runs: {missing})")
    variants = args.variant or list(VARIANTS)
    m = machine()
    t0 = time.perf_counter()
    recs = fitness_trials(args.out / "fitness", args.preset, pols, variants, args.fitness_seeds, args.workers)
    fitness = {v: {n: float(np.mean([recs[(v, n, s)]["fitness"] for s in range(args.fitness_seeds)])) for n in pols}
               for v in variants}
    labels_of = {str(p): method_label(f"bpnet:{p}") for ps in runs.values() for p in ps}
    res: dict = {"machine": m, "preset": args.preset, "policies": pols, "variants": {v: ALL_VARIANTS[v] for v in variants},
                 "fitness_seeds": args.fitness_seeds, "runs": {k: [str(p) for p in v] for k, v in runs.items()},
                 "fitness": fitness,
                 "fitness_per_seed": {v: {n: [recs[(v, n, s)]["fitness"] for s in range(args.fitness_seeds)] for n in pols}
                                      for v in variants},
                 "fitness_seconds": {v: float(np.mean([recs[(v, n, s)]["seconds"] for n in pols
                                                       for s in range(args.fitness_seeds)])) for v in variants},
                 "datasets": {}}
    names = list(pols)
    table = {n: [n, pols[n], *[f"{fitness[v][n]:.3f}" for v in variants]] for n in names}
    rho_rows = []
    for ds in args.datasets:
        cells_rows: dict[str, list[dict]] = {}
        for n in names:
            for p in runs[n]:
                label = labels_of[str(p)]
                rep = args.out / f"eval_{ds}_{label}"
                if not (rep / "summary.json").is_file():
                    run_cli("evaluate", "--method", f"bpnet:{p}", "--bop-root", str(args.bop_root), "--dataset", ds,
                            "--split", "test", "--out", str(rep), "--preset", args.preset,
                            "--set", "eval.max_instances=0", log=args.out / f"eval_{ds}_{label}.log")
                cells_rows.setdefault(n, []).append(_rows(rep, label))
        keys = sorted(set.intersection(*(set(r) for rs in cells_rows.values() for r in rs)))
        out_ds: dict = {"instances": len(keys), "metrics": {}}
        for metric in METRICS:
            cells = [np.stack([[_score(r[k], metric) for k in keys] for r in cells_rows[n]]) for n in names]
            acc = {n: float(c.mean()) for n, c in zip(names, cells)}
            out_ds["metrics"][metric] = {"accuracy": acc, "seeds": {n: len(c) for n, c in zip(names, cells)},
                                         "spearman": {}}
            for n in names:
                table[n].append(f"{acc[n]:.3f} ({len(runs[n])})")
            for v in variants:
                rb = spearman_bootstrap([fitness[v][n] for n in names], cells, n=args.draws, seed=0)
                out_ds["metrics"][metric]["spearman"][v] = rb
                rho_rows.append([v, ds, metric, f"{rb['rho']:+.2f} [{rb['ci'][0]:+.2f}, {rb['ci'][1]:+.2f}]",
                                 f"{rb['p_not_negative']:.3f}", f"{rb['p_permutation']:.3f}"])
        res["datasets"][ds] = out_ds
    res["seconds"] = time.perf_counter() - t0
    cmd = args.command or "python experiments/table4_fitness.py " + " ".join(argv if argv is not None else sys.argv[1:])
    head = ["training set", "policy", *[f"fitness: {v}" for v in variants],
            *[f"{ds} {mt} (seeds)" for ds in args.datasets for mt in METRICS]]
    lines = [f"## {args.title}", "",
             f"Measured on {machine_line(m)}. Command:", "", "```", cmd, "```", "",
             f"{len(names)} training sets (policies) at the `{args.preset}` preset; fitness: the mean of "
             f"{args.fitness_seeds} trials (seeds 0-{args.fitness_seeds - 1}) of each definition "
             f"({', '.join(f'`{v}`: ' + ' '.join(ALL_VARIANTS[v]) for v in variants)}); accuracy: mean over the training "
             "seeds (in brackets) and the same rendered instances.", "",
             md_table(head, [table[n] for n in names]), "",
             "Spearman correlation of each fitness with the accuracy over the sets (lower fitness, better registration: "
             "rho < 0). Interval and p(bootstrap): instances and training seeds resampled, the fraction of draws with "
             "rho >= 0. p(order): the permutation test over the orderings of the sets ("
             + (f"exact, all {len(names)}!" if len(names) <= 9 else f"{PERMUTATION_DRAWS:,} seeded random orderings") + ").", "",
             md_table(["fitness", "dataset", "metric", "Spearman rho [95% interval]", "p (bootstrap)", "p (order)"],
                      rho_rows)]
    save_json(args.key, res)
    write_section(args.key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
