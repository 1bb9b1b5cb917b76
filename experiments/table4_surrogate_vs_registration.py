"""Paper Table 4 analogue: does the surrogate's Chamfer follow registration accuracy?

Training sets of growing size and diversity (nested subsets of the curated designed
meshes standing in for MN40(01/05/10/50/full), plus optionally a policy's D_syn such
as the searched one). For each set, with the same budgets:

* the surrogate autoencoder is trained from scratch on point clouds of the set and
  scored on the target (bunny x 100 rotations): Chamfer x 10^3, lower is better;
* a registration network (BPNet by default) is trained on pairs of the set and
  evaluated (a) on BOP scenes rendered from the real LM-O / TUD-L object models and
  (b) on held-out registration pairs made from those same real models with the training
  pair protocol (the quick preset's rotation range), where CPU-budget networks are not
  swamped by full-SO(3) object poses.

The Spearman correlation between the Chamfer column and each accuracy column is
reported (negative = the two follow the same trend, as the paper claims).

    python experiments/table4_surrogate_vs_registration.py [--preset quick] [--policy runs/demo/best_policy.json]

Results: experiments/results/table4.json and the "table4" section of docs/results.md.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, machine_line, md_table, save_json, spearman, write_section  # noqa: E402

COLS = ["R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d", "AR"]
PAIR_COLS = ["pairs_R@10deg", "pairs_R@20deg", "pairs_rot_median_deg"]


def surrogate_chamfer(clouds: np.ndarray, cfg: dict, seed: int) -> float:
    from autosynth import seeding
    from autosynth.fitness import SCALE, evaluate_chamfer, train_surrogate
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters
    from autosynth.paths import resolve_data_path
    from autosynth.target import make_target

    spec = SurrogateSpec.from_config(cfg["surrogate"])
    model = SurrogateAE(spec)
    init_parameters(model, seeding.torch_generator(seed, "fitness", "init"))
    f = cfg["fitness"]
    train_surrogate(model, clouds, iterations=int(f["iterations"]), batch_size=int(f["batch_size"]),
                    lr=float(f["lr"]), seed=seeding.derive_int(seed, "fitness", "train"))
    t = cfg["target"]
    d_tgt = make_target(resolve_data_path(t["path"]), int(t["rotations"]), int(t["points"]), int(t.get("seed", 0) or 0))
    return float(evaluate_chamfer(model, d_tgt).mean() * SCALE)


def real_object_pairs(cfg: dict, n: int, seed: int) -> list:
    """``n`` registration pairs from the real LM-O and TUD-L models (training pair protocol)."""
    from autosynth.paths import resolve_data_path
    from autosynth.registration.pairs.datasets import PairDataset
    from autosynth.registration.pairs.make import PairConfig
    from autosynth.registration.pairs.meshes import load_mesh_file, mesh_files

    meshes = []
    for models in cfg["pipeline"]["render"].values():
        meshes += [load_mesh_file(f) for f in mesh_files(resolve_data_path(models))]
    ds = PairDataset(meshes, PairConfig.from_config(cfg["registration"]["pairs"]), seed, split="real-objects")
    return [ds.pair(i) for i in range(n)]


def pair_accuracy(spec: str, pairs: list) -> dict:
    from autosynth.registration.base import get_method
    from autosynth.registration.learned.train import pose_metrics

    method = get_method(spec)
    pred = np.stack([method.register(p.source, p.target).pose for p in pairs])
    gt = np.stack([p.pose for p in pairs])
    return pose_metrics(pred, gt, np.array([p.info.get("scale", 1.0) for p in pairs]))


def mesh_clouds(meshes: list, n: int, points: int, seed: int) -> np.ndarray:
    """``n`` point clouds cycling over ``meshes`` (fresh area-uniform samples each)."""
    from autosynth import seeding
    from autosynth.geometry.sampling import sample_triangles

    out = np.empty((n, points, 3), dtype=np.float32)
    for i in range(n):
        m = meshes[i % len(meshes)]
        tris = np.asarray(m.vertices, dtype=np.float64)[np.asarray(m.faces)]
        out[i] = sample_triangles(tris, points, seeding.rng(seed, "t4", i))[0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--net", default="bpnet", choices=["bpnet", "idam"])
    ap.add_argument("--sizes", default="1,2,4,8,13", help="designed-set sizes (nested subsets)")
    ap.add_argument("--policy", default=None, help="also a policy's D_syn (e.g. a searched best_policy.json)")
    ap.add_argument("--out", default="runs/exp-table4")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=60, help="held-out pairs from the real object models")
    args = ap.parse_args()

    from autosynth import seeding
    from autosynth.config import load_preset
    from autosynth.eval.bop_writer import scene_kwargs, write_scenes
    from autosynth.eval.evaluate import evaluate
    from autosynth.io import read_json
    from autosynth.paths import resolve_data_path
    from autosynth.policy import Policy
    from autosynth.registration.learned.train import train
    from autosynth.registration.pairs.meshes import load_mesh_file, mesh_files
    from autosynth.synth import generate_meshes, generate_points

    cfg = load_preset(args.preset)
    m = machine()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()

    # evaluation data: scenes rendered from the real object models, as in the pipeline
    bop = out / "bop"
    r = cfg["eval"]["render"]
    for name, models in cfg["pipeline"]["render"].items():
        if not (bop / name / "test").is_dir():
            write_scenes(bop, name, resolve_data_path(models), num_scenes=int(r["scenes"]),
                         images_per_scene=int(r["images_per_scene"]),
                         seed=seeding.derive_int(args.seed, "bop", name) % 2**31, overwrite=True,
                         **scene_kwargs(cfg, name))

    files = []
    for f in mesh_files(resolve_data_path(cfg["pipeline"]["designed"])):
        try:
            files.append((f, load_mesh_file(f)))
        except Exception:  # point clouds have no faces: not a training mesh
            continue
    order = seeding.rng(args.seed, "table4").permutation(len(files))
    sets: list[tuple[str, list, np.ndarray]] = []
    n_clouds, pts = int(cfg["fitness"]["num_shapes"]), int(cfg["surrogate"]["points"])
    for k in [int(s) for s in args.sizes.split(",")]:
        k = min(k, len(files))
        meshes = [files[i][1] for i in order[:k]]
        sets.append((f"designed-{k:02d}", meshes, mesh_clouds(meshes, n_clouds, pts, args.seed)))
    if args.policy:
        p = read_json(args.policy, "policy")
        pol = Policy.from_dict(p.get("policy", p))
        n_reg = int(cfg["registration"]["train"]["num_shapes"])
        sets.append((f"AutoSynth({pol})", list(generate_meshes(pol, n_reg, args.seed)),
                     generate_points(pol, n_clouds, pts, args.seed)))

    pairs = real_object_pairs(cfg, args.pairs, args.seed)
    rows = []
    for name, meshes, clouds in sets:
        t0 = time.perf_counter()
        cd = surrogate_chamfer(clouds, cfg, args.seed)
        t_sur = time.perf_counter() - t0
        run = out / "models" / f"{args.net}-{name.split('(')[0]}"
        if run.exists():
            shutil.rmtree(run)
        t0 = time.perf_counter()
        train(args.net, "meshes", cfg, run, seed=args.seed, meshes=meshes, progress=False)
        t_reg = time.perf_counter() - t0
        acc: dict[str, list[float]] = {c: [] for c in COLS}
        ns = 0
        for ds in cfg["pipeline"]["render"]:
            s = evaluate([f"{args.net}:{run}"], bop, ds, out=out / "eval" / name.split("(")[0] / ds,
                         max_instances=cfg["eval"]["max_instances"] or None, config=cfg)
            entry = next(iter(s.values()))
            for c in COLS:
                acc[c].append(float(entry[c]) * int(entry["n"]))
            ns += int(entry["n"])
        pa = pair_accuracy(f"{args.net}:{run}", pairs)
        row = {"set": name, "meshes": len(meshes), "chamfer": cd, "n": ns,
               **{c: sum(v) / max(ns, 1) for c, v in acc.items()},
               "pairs_R@10deg": pa["R@10deg"], "pairs_R@20deg": pa["R@20deg"], "pairs_rot_median_deg": pa["rot_median_deg"],
               "surrogate_s": t_sur, "registration_s": t_reg}
        rows.append(row)
        print(row, flush=True)

    chamfers = [r["chamfer"] for r in rows]
    rho = {c: spearman(chamfers, [r[c] for r in rows]) for c in COLS + PAIR_COLS}
    res = {"machine": m, "preset": args.preset, "net": args.net, "rows": rows, "spearman_vs_chamfer": rho,
           "seconds": time.perf_counter() - t_all}
    save_json("table4", res)
    cmd = f"python experiments/table4_surrogate_vs_registration.py --preset {args.preset} --net {args.net}" + (
        f" --policy {args.policy}" if args.policy else "")
    text = "\n".join([
        "## Table 4 analogue: surrogate Chamfer vs registration accuracy",
        "",
        f"Command: `{cmd}` ({res['seconds'] / 60:.0f} min). Machine: {machine_line(m)}.",
        f"{args.net} trained with the {args.preset} budget on each set; accuracy over "
        f"the rendered LM-O and TUD-L scenes (instance-weighted).",
        "",
        "BOP scenes (rendered from the real models, full object poses):",
        "",
        md_table(["training set", "meshes", "n"] + COLS + ["Chamfer x10^3"],
                 [[r["set"], r["meshes"], r["n"]] + [r[c] for c in COLS] + [r["chamfer"]] for r in rows]),
        "",
        f"Held-out pairs from the real LM-O/TUD-L models ({args.pairs} pairs, training pair protocol):",
        "",
        md_table(["training set", "R@10deg", "R@20deg", "median rot. error (deg)", "Chamfer x10^3"],
                 [[r["set"], r["pairs_R@10deg"], r["pairs_R@20deg"], r["pairs_rot_median_deg"], r["chamfer"]] for r in rows]),
        "",
        "Spearman correlation of the Chamfer column with each accuracy column "
        "(for accuracies, -1 = lower Chamfer always goes with higher accuracy, as the paper claims; "
        "for the median rotation error, +1):",
        "",
        md_table(COLS + PAIR_COLS, [[rho[c] for c in COLS + PAIR_COLS]]),
    ])
    write_section("table4", text)
    print(text)


if __name__ == "__main__":
    main()
