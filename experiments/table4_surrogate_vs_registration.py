"""Paper Table 4 analogue: does the surrogate's Chamfer follow registration accuracy?

At the budget of the Table 6 analogue, over six training sets: the four of
`experiments/table6_feedback.py` (searched policy, no-feedback random policy, full-range
policy, the 13 designed meshes), whose trained networks and evaluations are reused from
its output folder (as many training seeds as it ran), and nested subsets of the designed meshes (``--sizes``, default 1 and 4
meshes, standing in for the paper's MN40(01/05/...) subsets), trained here with
``--seeds`` training seeds each (two at a time, one thread each) and evaluated on the same
rendered LM-O and TUD-L instances. For every set:

* the surrogate autoencoder is trained from scratch with the preset's fitness budget on
  point clouds of the set and scored on the target (bunny x rotations): Chamfer x 10^3,
  lower is better. For the three policies this is exactly the search's fitness
  (`autosynth.fitness.run_trial`); for mesh sets the same training on clouds sampled from
  the meshes. Mean over ``--chamfer-seeds`` surrogate seeds;
* the registration accuracy (AR, R@10deg) is the mean over training seeds and instances.

The Spearman correlation between the Chamfer column and each accuracy column over the
sets is reported with a 95% bootstrap interval (instances resampled, shared by all sets;
training seeds resampled per set), p(bootstrap) = the fraction of draws with rho >= 0, and
p(order) = the exact permutation test over the orderings of the sets (with few sets, a
negative rho can arise by chance). The paper's claim is rho < 0: lower Chamfer, better
registration.

    python experiments/table6_feedback.py --preset cpu --seeds 3 --search runs/demo   # first (--seeds 1 will do)
    python experiments/table4_surrogate_vs_registration.py --preset cpu --seeds 2 [--table6 runs/exp-table6]

Every stage goes through the command line and is skipped when its output exists (an
interrupted run continues). Writes the "table4" section of docs/results_log.md and
experiments/results/table4.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    machine,
    machine_line,
    md_table,
    run_cli,
    save_json,
    seeds_bootstrap,
    spearman_bootstrap,
    write_section,
)
from table6_feedback import DATASETS, SETS, _instances, _values  # noqa: E402

METRICS = ("R@10deg", "AR")


def surrogate_chamfer(kind: str, source: str, preset: str, seed: int, num_clouds: int | None = None) -> float:
    """Surrogate Chamfer x10^3 on the preset's target after training on clouds of a set.

    ``kind`` "policy": ``source`` is a policy JSON, scored by the search's own fitness
    function; "meshes": ``source`` is a mesh folder, clouds cycle over its meshes."""
    from autosynth import seeding
    from autosynth.config import load_preset
    from autosynth.device import set_threads

    cfg = load_preset(preset)
    cfg["threads"] = 1
    if kind == "policy":
        from autosynth.fitness import run_trial
        from autosynth.policy import Policy

        pol = Policy.from_dict(json.loads(Path(source).read_text()))
        return float(run_trial(pol, None, cfg, seed)["fitness"])

    from autosynth.fitness.training import SCALE, evaluate_chamfer, train_surrogate
    from autosynth.geometry.surface_sampling import sample_triangles
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters
    from autosynth.paths import resolve_data_path
    from autosynth.registration.pairs.meshes import load_training_meshes
    from autosynth.target import make_target

    set_threads(1)
    with warnings.catch_warnings():  # point clouds in the folder are skipped, as training skips them
        warnings.simplefilter("ignore")
        meshes = load_training_meshes(source, 10**6, seed)
    f = cfg["fitness"]
    n = int(num_clouds or f["num_shapes"])
    spec = SurrogateSpec.from_config(cfg["surrogate"])
    clouds = np.empty((n, spec.points, 3), dtype=np.float32)
    for i in range(n):  # fresh area-uniform samples of the meshes in turn
        m = meshes[i % len(meshes)]
        tris = np.asarray(m.vertices, dtype=np.float64)[np.asarray(m.faces)]
        clouds[i] = sample_triangles(tris, spec.points, seeding.rng(seed, "table4", "clouds", i))[0]
    model = SurrogateAE(spec)
    init_parameters(model, seeding.torch_generator(seed, "fitness", "init"))
    train_surrogate(model, clouds, iterations=int(f["iterations"]), batch_size=int(f["batch_size"]),
                    lr=float(f["lr"]), seed=seeding.derive_int(seed, "fitness", "train"))
    t = cfg["target"]
    d_tgt = make_target(resolve_data_path(t["path"]), int(t["rotations"]), int(t["points"]), int(t.get("seed", 0) or 0))
    return float(evaluate_chamfer(model, d_tgt, int(f.get("eval_batch", 25))).mean() * SCALE)


def triangle_mesh_files(folder) -> list[Path]:
    """The mesh files below ``folder`` that hold a triangle mesh (training skips point clouds)."""
    from autosynth.errors import InputError
    from autosynth.registration.pairs.meshes import load_mesh_file, mesh_files

    files = []
    for f in mesh_files(folder):
        try:
            load_mesh_file(f)
        except InputError:  # a point cloud without faces is not a training mesh
            continue
        files.append(f)
    return files


def designed_subsets(folder: Path, out: Path, sizes: list[int], seed: int) -> dict[str, Path]:
    """Nested subsets of the designed meshes (a seeded order), as folders of links to the files."""
    from autosynth import seeding

    files = triangle_mesh_files(folder)
    order = seeding.rng(seed, "table4", "designed").permutation(len(files))
    subsets = {}
    for k in sizes:
        if not 1 <= k < len(files):
            raise SystemExit(f"--sizes: {k} is not between 1 and {len(files) - 1} (the full {folder} "
                             f"is the Table 6 designed set)")
        d = out / "designed" / f"designed-{k:02d}"
        d.mkdir(parents=True, exist_ok=True)
        for i in order[:k]:
            link = d / files[i].name
            if not link.exists():
                link.symlink_to(files[i].resolve())
        subsets[f"designed-{k:02d}"] = d
    return subsets


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--table6", default="runs/exp-table6", help="output folder of experiments/table6_feedback.py")
    ap.add_argument("--sizes", default="1,4", help="designed-subset sizes trained here (nested subsets)")
    ap.add_argument("--seeds", type=int, default=2, help="training seeds per new set (0 .. N-1)")
    ap.add_argument("--chamfer-seeds", type=int, default=2, help="surrogate seeds per set")
    ap.add_argument("--out", default="runs/exp-table4")
    ap.add_argument("--seed", type=int, default=0, help="seed of the subsets' mesh order")
    ap.add_argument("--jobs", type=int, default=2, help="trainings (and surrogates) run at once, one thread each")
    ap.add_argument("--draws", type=int, default=4000, help="bootstrap draws")
    args = ap.parse_args(argv)

    from autosynth.paths import resolve_data_path

    m = machine()
    t_all = time.perf_counter()
    t6, out = Path(args.table6), Path(args.out)
    t6_json = Path(__file__).resolve().parent / "results" / "table6.json"
    missing = [p for p in [t6 / "bop", *(t6 / "eval" / ds / "instances.csv" for ds in DATASETS)] if not p.exists()]
    if missing or not t6_json.exists():
        raise SystemExit(f"{t6}: no finished Table 6 run ({', '.join(map(str, missing)) or t6_json} missing); run "
                         f"`python experiments/table6_feedback.py --preset {args.preset} --out {t6}` first")
    t6_res = json.loads(t6_json.read_text())
    if t6_res["preset"] != args.preset:
        raise SystemExit(f"{t6_json}: Table 6 ran at preset {t6_res['preset']}, not {args.preset}")
    net = t6_res["net"]
    max_inst = max(t["instances"] for t in t6_res["datasets"].values())
    designed = resolve_data_path("data:common_meshes")
    subsets = designed_subsets(designed, out, [int(s) for s in args.sizes.split(",") if s], args.seed)

    # the new sets' trainings, seed-major, --jobs at a time (finished runs kept, started ones resumed)
    runs = {(s, k): out / "models" / f"{net}-{s}-seed{k}" for k in range(args.seeds) for s in subsets}
    times: dict[str, float] = {}

    def train(key):
        s, k = key
        run = runs[key]
        if (run / "metrics.json").exists():
            return
        cmd = ["train", net, "--data", str(subsets[s]), "--preset", args.preset, "--seed", str(k), "--out", str(run)]
        if args.jobs > 1:
            cmd += ["--set", "threads=1"]
        if (run / "last.pt").exists():
            cmd.append("--resume")
        t0 = time.perf_counter()
        run_cli(*cmd, log=out / "logs" / f"train-{s}-seed{k}.log")
        times[f"train-{s}-seed{k}"] = time.perf_counter() - t0

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        list(pool.map(train, list(runs)))

    def evaluate(ds):  # the same instances as Table 6 (same scenes, same cap); RANSAC again as a check
        rep = out / "eval" / ds
        if (rep / "summary.json").exists():
            return
        cmd = ["evaluate", "--bop-root", str(t6 / "bop"), "--dataset", ds, "--split", "test", "--out", str(rep),
               "--preset", args.preset, "--max-instances", str(max_inst), "--no-progress", "--method", "ransac"]
        for run in runs.values():
            cmd += ["--method", f"{net}:{run}"]
        if args.jobs > 1:
            cmd += ["--set", "threads=1", "--set", "eval.workers=1"]
        t0 = time.perf_counter()
        run_cli(*cmd, log=out / "logs" / f"evaluate-{ds}.log")
        times[f"evaluate-{ds}"] = time.perf_counter() - t0

    with ThreadPoolExecutor(min(max(1, args.jobs), len(DATASETS))) as pool:
        list(pool.map(evaluate, list(DATASETS)))

    # surrogate Chamfer of every set, cached in OUT/chamfer.json
    sources = {s: ("policy", str(t6 / "policies" / f"{s}.json")) for s, _ in SETS if s != "designed"}
    sources["designed"] = ("meshes", str(designed))
    sources.update({s: ("meshes", str(d)) for s, d in subsets.items()})
    ch_path = out / "chamfer.json"
    chamfer = json.loads(ch_path.read_text()) if ch_path.exists() else {}
    todo = [(s, c) for s in sources for c in range(args.chamfer_seeds) if str(c) not in chamfer.get(s, {})]
    if todo:
        t0 = time.perf_counter()
        import multiprocessing as mp

        with ProcessPoolExecutor(max(1, args.jobs), mp_context=mp.get_context("spawn")) as pool:
            futs = {key: pool.submit(surrogate_chamfer, *sources[key[0]], args.preset, key[1]) for key in todo}
            for (s, c), fut in futs.items():
                chamfer.setdefault(s, {})[str(c)] = fut.result()
                print(f"chamfer {s} seed {c}: {chamfer[s][str(c)]:.3f}", flush=True)
                ch_path.write_text(json.dumps(chamfer, indent=1))
        times["chamfer"] = time.perf_counter() - t0

    report(args, out, t6, t6_res, net, runs, subsets, chamfer, m, times, time.perf_counter() - t_all)


def table6_specs(summary: dict, net: str) -> dict[str, list[str]]:
    """The Table 6 networks evaluated in a summary, per training set, by their run-folder
    names (NET-SET-seedK), in seed order. The run may hold fewer seeds than the committed
    Table 6 (e.g. ``--seeds 1`` to save time): every set must have the same number."""
    found: dict[str, list[tuple[int, str]]] = {s: [] for s, _ in SETS}
    for spec in summary:
        name = Path(spec.split(":", 1)[-1]).name
        for s in found:
            prefix = f"{net}-{s}-seed"
            if name.startswith(prefix) and name[len(prefix):].isdigit():
                found[s].append((int(name[len(prefix):]), spec))
    counts = {s: len(v) for s, v in found.items()}
    if min(counts.values()) == 0 or len(set(counts.values())) > 1:
        raise SystemExit(f"Table 6 evaluation: seeds per training set differ or are missing ({counts})")
    return {s: [sp for _, sp in sorted(v)] for s, v in found.items()}


def report(args, out, t6, t6_res, net, runs, subsets, chamfer, m, times, secs) -> None:
    names = [s for s, _ in SETS] + list(subsets)
    meshes = {s: None for s, _ in SETS if s != "designed"}
    from autosynth.paths import resolve_data_path

    meshes["designed"] = len(triangle_mesh_files(resolve_data_path("data:common_meshes")))
    meshes.update({s: len(triangle_mesh_files(d)) for s, d in subsets.items()})
    ch = {s: float(np.mean(list(chamfer[s].values()))) for s in names}
    t6_seeds = len(table6_specs(_instances(t6 / "eval" / next(iter(DATASETS)))[0], net)["searched"])
    res = {"machine": m, "preset": args.preset, "net": net, "seconds": secs, "stage_seconds": times,
           "table6_seeds": t6_seeds, "seeds": args.seeds, "chamfer_seeds": args.chamfer_seeds,
           "chamfer": {s: {"mean": ch[s], "per_seed": chamfer[s]} for s in names}, "datasets": {}}
    lines = [
        "## Table 4 analogue: surrogate Chamfer vs registration accuracy",
        "",
        f"Command: `python experiments/table4_surrogate_vs_registration.py --preset {args.preset} --seeds {args.seeds}"
        f" --sizes {args.sizes}` after `python experiments/table6_feedback.py --preset {args.preset}"
        f" --seeds {t6_seeds}` ({secs / 60:.0f} min, cached stages excluded). "
        f"Machine: {machine_line(m)}.",
        f"{len(names)} training sets at the {args.preset} budget: the four of Table 6 ({net}, {t6_seeds} training seed(s) each, "
        f"trainings and evaluations reused) and {len(subsets)} nested subsets of the designed meshes "
        f"({args.seeds} training seed(s) each, trained here); every network scored on the Table 6 instances. "
        f"Chamfer: the surrogate trained with the preset's fitness budget on clouds of the set, "
        f"scored on the target (x10^3, mean of {args.chamfer_seeds} surrogate seeds; for the three "
        f"policies the search's own fitness).",
        "",
    ]
    rows = {s: [s, meshes[s], ch[s]] for s in names}
    rho_rows = []
    for ds in DATASETS:
        s6, rows6 = _instances(t6 / "eval" / ds)
        sum4, rows4 = _instances(out / "eval" / ds)
        lab6 = {spec: e.get("label", spec) for spec, e in s6.items()}
        lab4 = {spec: e.get("label", spec) for spec, e in sum4.items()}
        keys = sorted(rows6[lab6["ransac"]])
        if sorted(rows4[lab4["ransac"]]) != keys:
            raise SystemExit(f"{out / 'eval' / ds}: not the Table 6 instances")
        ransac_same = float(np.mean([rows4[lab4["ransac"]][k]["rot_err_deg"] == rows6[lab6["ransac"]][k]["rot_err_deg"]
                                     for k in keys]))
        table = {"instances": len(keys), "ransac_rows_identical": ransac_same, "metrics": {}}
        for metric in METRICS:
            cells = {}
            for s, specs in table6_specs(s6, net).items():  # the Table 6 runs, found by their folder names
                cells[s] = np.stack([_values(rows6[lab6[sp]], keys, metric) for sp in specs])
            for s in subsets:
                cells[s] = np.stack([_values(rows4[lab4[f"{net}:{runs[(s, k)]}"]], keys, metric)
                                     for k in range(args.seeds)])
            boot = seeds_bootstrap(cells, n=args.draws, seed=0)
            rb = spearman_bootstrap([ch[s] for s in names], [cells[s] for s in names], n=args.draws, seed=0)
            table["metrics"][metric] = {"cells": boot["cells"], "spearman": rb}
            for s in names:
                c = boot["cells"][s]
                rows[s].append(f"{c['mean']:.3f} [{c['ci'][0]:.3f}, {c['ci'][1]:.3f}] ({len(c['per_seed'])})")
            rho_rows.append([ds, metric, f"{rb['rho']:+.2f} [{rb['ci'][0]:+.2f}, {rb['ci'][1]:+.2f}]",
                             f"{rb['p_not_negative']:.3f}", f"{rb['p_permutation']:.3f}"])
        res["datasets"][ds] = table
    head = ["training set", "meshes", "Chamfer x10^3"] + [f"{ds} {mt}" for ds in DATASETS for mt in METRICS]
    lines += [md_table(head, [rows[s] for s in names]), "",
              "Cells: mean over training seeds and instances [95% bootstrap interval] (training seeds).", "",
              "Spearman correlation of the Chamfer with the accuracy over the sets (the paper's claim: rho < 0). "
              "Interval and p(bootstrap): instances (and training seeds) resampled, the fraction of draws with "
              "rho >= 0: how sure the sets' scores are. p(order): the exact permutation test over the "
              f"{len(names)}! orderings of the sets, the fraction with rho at most the observed one: whether "
              "so few sets could show this order by chance.", "",
              md_table(["dataset", "metric", "Spearman rho [95% interval]", "p (bootstrap)", "p (order)"], rho_rows)]
    save_json("table4", res)
    write_section("table4", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
