"""Paper Table 6 analogue: is the surrogate's feedback useful? With training seeds and intervals.

Trains the same network with the same budget on four training sets: the searched policy
(surrogate feedback), a no-feedback policy (uniformly random, as `autosynth pipeline
--ablations` draws it), the full-range policy and the designed mesh set (curated meshes
standing in for ModelNet40); ``--seeds`` training seeds each, two trainings at a time with
one thread each (``--jobs``). All of them, and RANSAC(FPFH) as the classical reference,
are evaluated on the same rendered LM-O and TUD-L scenes (arbitrary poses, occluders):

    python experiments/table6_feedback.py --preset cpu --seeds 3 [--search RUN] [--out runs/exp-table6]

``--search RUN``: take the searched policy from RUN/best_policy.json (a pipeline or search
run folder, e.g. ``runs/demo``: quick and cpu search alike) instead of running
``autosynth search`` into OUT/search. Every stage goes through the command line and is
skipped when its output exists, so an interrupted run continues where it stopped.

Per cell: the mean over seeds and instances, a 95% percentile bootstrap interval
(instances resampled, seeds resampled per cell) and the per-seed means; per alternative:
the paired difference searched minus it, with its interval (`_common.seeds_bootstrap`).
Writes the "table6" section of docs/results_log.md and experiments/results/table6.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from autosynth.registration.learned.describe import describe_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, machine_line, md_table, run_cli, save_json, seeds_bootstrap, write_section  # noqa: E402

SETS = [("searched", "surrogate-guided search (AutoSynth)"), ("random", "no-feedback (random policy)"),
        ("full-range", "full-range"), ("designed", "designed meshes (MN40 stand-in)")]
DATASETS = {"lmo": "data:bop_lmo/models", "tudl": "data:bop_tudl/models"}
METRICS = ("R@5deg", "R@10deg", "t@5cm", "AR")


def _timed(times: dict, key: str, fn) -> None:
    t0 = time.perf_counter()
    fn()
    times[key] = time.perf_counter() - t0


def policies(out: Path, search: Path | None, preset: str, seed: int) -> tuple[dict[str, Path], dict]:
    """Policy JSON files of the three generated sets (searched, random, full-range), and the
    search's best_policy.json (policy and fitness; experiments/table7_finetune.py reads it)."""
    from autosynth import seeding
    from autosynth.policy import Policy

    pol_dir = out / "policies"
    pol_dir.mkdir(parents=True, exist_ok=True)
    if search is None:
        search = out / "search"
        if not (search / "best_policy.json").exists():
            run_cli(*["search", "--preset", preset, "--out", str(search), "--seed", str(seed)]
                 + (["--resume"] if (search / "journal.jsonl").exists() else []))
    best = json.loads((search / "best_policy.json").read_text())
    pols = {"searched": Policy.from_dict(best["policy"]), "full-range": Policy.full_range(),
            # the pipeline's no-feedback draw (autosynth.pipeline: one uniformly random policy from the run seed)
            "random": Policy.random(seeding.rng(seed, "no-feedback"))}
    paths = {}
    for name, pol in pols.items():
        paths[name] = pol_dir / f"{name}.json"
        pol.save(paths[name])
    return paths, best


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds per training set (0 .. N-1)")
    ap.add_argument("--net", default="bpnet", choices=["bpnet", "idam"])
    ap.add_argument("--out", default="runs/exp-table6")
    ap.add_argument("--search", default=None, help="run folder whose best_policy.json is the searched policy")
    ap.add_argument("--seed", type=int, default=0, help="seed of the search, the random policy and the datasets")
    ap.add_argument("--jobs", type=int, default=2, help="trainings run at once (one torch thread each when > 1)")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--images-per-scene", type=int, default=10)
    ap.add_argument("--render-seed", type=int, default=9100)
    ap.add_argument("--max-instances", type=int, default=200, help="target instances scored per dataset")
    ap.add_argument("--designed", default="data:common_meshes")
    ap.add_argument("--draws", type=int, default=4000, help="bootstrap draws")
    args = ap.parse_args(argv)

    from autosynth import seeding
    from autosynth.paths import resolve_data_path

    m = machine()
    out = Path(args.out)
    times: dict[str, float] = {}
    t_all = time.perf_counter()
    pols, best = policies(out, Path(args.search) if args.search else None, args.preset, args.seed)
    data = {"designed": str(resolve_data_path(args.designed))}
    n_shapes = _num_shapes(args.preset)
    for name, pol in pols.items():
        h5 = out / "data" / f"{name}.h5"
        data[name] = str(h5)
        if not h5.exists():
            ds_seed = seeding.derive_int(args.seed, "data", name) % (2**31)
            _timed(times, f"data-{name}", lambda pol=pol, h5=h5, s=ds_seed: run_cli(
                *["generate", "--policy", str(pol), "--seed", str(s), "--out", str(h5), "--preset", args.preset,
                 "--num-shapes", str(n_shapes)]))

    # trainings, --jobs at a time; a finished run (metrics.json) is kept, a started one resumed
    # seed-major order: after any number of rounds every set has the same number of seeds done
    runs = {(s, k): out / "models" / f"{args.net}-{s}-seed{k}" for k in range(args.seeds) for s, _ in SETS}

    def train(key):
        s, k = key
        run = runs[key]
        if (run / "metrics.json").exists():
            return
        cmd = ["train", args.net, "--data", data[s], "--preset", args.preset, "--seed", str(k), "--out", str(run)]
        if args.jobs > 1:
            cmd += ["--set", "threads=1"]
        if (run / "last.pt").exists():
            cmd.append("--resume")
        _timed(times, f"train-{s}-seed{k}", lambda: run_cli(*cmd, log=out / "logs" / f"train-{s}-seed{k}.log"))

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        list(pool.map(train, list(runs)))

    # evaluation data: rendered LM-O and TUD-L scenes
    bop = out / "bop"
    for ds, models in DATASETS.items():
        if not (bop / ds / "test").exists():
            _timed(times, f"render-{ds}", lambda ds=ds, models=models: run_cli(
                *["render-bop", "--out", str(bop), "--models", str(resolve_data_path(models)), "--dataset", ds,
                 "--scenes", str(args.scenes), "--images-per-scene", str(args.images_per_scene),
                 "--seed", str(args.render_seed), "--preset", args.preset]))

    def evaluate(ds):
        rep = out / "eval" / ds
        if (rep / "summary.json").exists():
            return
        cmd = ["evaluate", "--bop-root", str(bop), "--dataset", ds, "--split", "test", "--out", str(rep),
               "--preset", args.preset, "--max-instances", str(args.max_instances), "--no-progress",
               "--method", "ransac"]
        for run in runs.values():
            cmd += ["--method", f"{args.net}:{run}"]
        if args.jobs > 1:  # the two datasets side by side, one process each
            cmd += ["--set", "threads=1", "--set", "eval.workers=1"]
        _timed(times, f"evaluate-{ds}", lambda: run_cli(*cmd, log=out / "logs" / f"evaluate-{ds}.log"))

    with ThreadPoolExecutor(min(max(1, args.jobs), len(DATASETS))) as pool:
        list(pool.map(evaluate, list(DATASETS)))

    report(args, out, runs, pols, best, m, times, time.perf_counter() - t_all)


def _num_shapes(preset: str) -> int:
    from autosynth.config import load_preset

    return int(load_preset(preset)["registration"]["train"]["num_shapes"])


def _instances(rep: Path) -> tuple[dict, dict[str, dict[tuple, dict]]]:
    summary = json.loads((rep / "summary.json").read_text())
    rows: dict[str, dict[tuple, dict]] = {}
    with open(rep / "instances.csv") as fh:
        for r in csv.DictReader(fh):
            rows.setdefault(r["method"], {})[(r["scene_id"], r["im_id"], r["gt_id"])] = r
    return summary, rows


def _values(rows: dict[tuple, dict], keys: list[tuple], metric: str) -> np.ndarray:
    def one(r):
        if metric == "AR":
            return float(r["ar"])
        if metric.startswith("R@"):
            return float(float(r["rot_err_deg"]) < float(metric[2:-3]))
        return float(float(r["trans_err_cm"]) < float(metric[2:-2]))  # t@5cm
    return np.array([one(rows[k]) for k in keys])


def report(args, out: Path, runs: dict, pols: dict, best: dict, m: dict, times: dict, secs: float) -> None:
    res = {"machine": m, "preset": args.preset, "net": args.net, "seeds": args.seeds, "seconds": secs,
           "best_policy": best,
           "stage_seconds": times, "policies": {k: json.loads(Path(p).read_text()) for k, p in pols.items()},
           "datasets": {}}
    # wall time per training from its metrics.json; a run resumed after an interruption is
    # scaled from the steps of its last part to the whole budget
    train_s, resumed = [], 0
    for run in runs.values():
        mt = json.loads((run / "metrics.json").read_text())
        part = int(mt.get("steps_this_run") or mt["steps"])
        resumed += part < int(mt["steps"])
        train_s.append(float(mt["seconds"]) * int(mt["steps"]) / max(1, part))
    res["training_seconds"] = {"min": min(train_s), "max": max(train_s), "mean": float(np.mean(train_s)),
                               "resumed_runs_scaled": resumed}
    net = describe_run(next(iter(runs.values())))["name"]  # the network the runs hold (BPNet, FPFH-metric, ...)
    lines = [
        "## Table 6 analogue: effectiveness of the surrogate's feedback",
        "",
        f"Command: `python experiments/table6_feedback.py --preset {args.preset} --seeds {args.seeds}"
        + (f" --search {args.search}" if args.search else "") + f"` ({secs / 60:.0f} min, cached stages excluded). "
        f"Machine: {machine_line(m)}.",
        f"{net} trained {len(runs)} times (4 training sets x {args.seeds} seeds, {args.jobs} at a time"
        + (", one thread each" if args.jobs > 1 else "") + ")"
        + f", {min(train_s) / 60:.0f}-{max(train_s) / 60:.0f} min per training"
        + (f" ({resumed} resumed after an interruption, scaled to the whole budget)" if resumed else "")
        + f"; evaluated on {args.scenes} x {args.images_per_scene} rendered images per dataset "
        f"(render seed {args.render_seed}, occluders on), at most {args.max_instances} target instances each.",
        f"Searched policy: `{json.dumps(res['policies']['searched'])}`.",
        "",
        "Cells: mean over seeds and instances [95% bootstrap interval]; per-seed means in brackets after it. "
        "Differences: searched minus the row, paired over instances, with its interval and the fraction "
        "of bootstrap draws in which searched is not better (p).",
        "",
    ]
    verdicts = []
    for ds in DATASETS:
        rep = out / "eval" / ds
        summary, rows = _instances(rep)
        labels = {spec: e.get("label", spec) for spec, e in summary.items()}
        ransac = rows[labels["ransac"]]
        keys = sorted(ransac)
        table = {"instances": len(keys), "metrics": {}}
        head = ["training set", *METRICS]
        body, diffs = [], []
        for metric in METRICS:
            cells = {s: np.stack([_values(rows[labels[f"{args.net}:{runs[(s, k)]}"]], keys, metric)
                                  for k in range(args.seeds)]) for s, _ in SETS}
            cells["ransac"] = _values(ransac, keys, metric)[None]
            table["metrics"][metric] = seeds_bootstrap(cells, reference="searched", n=args.draws, seed=0)
        for s, name in SETS + [("ransac", "RANSAC(FPFH), same instances (classical reference)")]:
            row = [name]
            for metric in METRICS:
                c = table["metrics"][metric]["cells"][s]
                per = "" if len(c["per_seed"]) < 2 else " (" + ", ".join(f"{v:.2f}" for v in c["per_seed"]) + ")"
                row.append(f"{c['mean']:.3f} [{c['ci'][0]:.3f}, {c['ci'][1]:.3f}]{per}")
            body.append(row)
        for s, name in SETS[1:] + [("ransac", "RANSAC(FPFH)")]:
            row = [f"searched - {name}"]
            for metric in METRICS:
                d = table["metrics"][metric]["differences"][s]
                row.append(f"{d['mean']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}] p={d['p_not_better']:.2f}")
            diffs.append(row)
        # the per-instance AR shares average to the evaluation's own AR (one object per image)
        table["ar_mean_minus_summary_max"] = max(
            abs(float(np.mean([float(r["ar"]) for r in rows[labels[spec]].values()])) - float(e["AR"]))
            for spec, e in summary.items())
        ar = table["metrics"]["AR"]["differences"]
        groups = {"above": [s for s, _ in SETS[1:] if ar[s]["ci"][0] > 0],
                  "below": [s for s, _ in SETS[1:] if ar[s]["ci"][1] < 0]}
        groups["not separated from"] = [s for s, _ in SETS[1:] if s not in groups["above"] + groups["below"]]
        verdicts.append(f"{ds}: in AR the searched set is " + "; ".join(
            f"{k} {', '.join(v)}" for k, v in groups.items() if v))
        res["datasets"][ds] = table
        lines += [f"### `{ds}` ({len(keys)} target instances)", "", md_table(head, body), "",
                  md_table(["paired difference", *METRICS], diffs), ""]
    res["verdict"] = verdicts
    lines += ["Ordering (searched minus each alternative, 95% interval of the AR difference excluding 0 or not): "
              + "; ".join(verdicts) + "."]
    save_json("table6", res)
    write_section("table6", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
