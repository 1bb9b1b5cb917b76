"""Table 4 for a training-free fitness idea: does D_syn cover the features the network will see?

The `cpu` network is a learned metric on dense FPFH (`registration.bpnet.learned:
fpfh_metric`): what it learns from D_syn(P) is a map of the FPFH histograms of D_syn's
partial views. So a policy whose views' histograms lie near those of the objects it will
register might train a better metric, and that can be measured without training anything.
For every training set of the ``--accuracy`` files (`table4_fitness.py` results, pooled as
`table4_known.py` pools them) this script makes ``--shapes`` meshes of the policy (seed 0),
one training pair of each exactly as `autosynth train` makes them (``registration.pairs`` of
the preset, the observed partial view with the sensor model, its dense FPFH at the preset's
scales), and scores, for each reference set R of view features:

* ``cover_R``: the mean over R's points of the distance to the nearest D_syn view feature
  (how well D_syn covers R; lower should mean better registration);
* ``reach_R``: the mean over D_syn's points of the distance to the nearest R feature (how much
  of D_syn lies near R).

References: ``bunny`` (``--views`` views of the search's target, the views of eq. 1's score,
`autosynth.fitness.registration.target_views`), ``lmo`` and ``tudl`` (as many views of the
objects of ``--models DATASET=FOLDER``, the BOP models the accuracy is measured on). The
control that never sees a target, ``spread``: the mean distance from the second half of
D_syn's view features to the first half's (how diverse D_syn's own views are).

Per definition, dataset and metric: the Spearman correlation with accuracy over the sets,
its 95% interval with the sets resampled and the one-sided permutation p
(`table4_known.correlations`).

    python experiments/fpfh_coverage.py --accuracy experiments/results/table4_fitness.json \\
        --accuracy experiments/results/table4_fresh.json \\
        --models lmo=../shared/data/bop_lmo/models --models tudl=../shared/data/bop_tudl/models [--key fpfh_coverage]

Writes the KEY section of docs/results_log.md and experiments/results/KEY.json.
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
from _common import machine, machine_line, md_table, save_json, write_section  # noqa: E402
from machine_limit import describe, matmul_reference  # noqa: E402
from table4_known import correlations, pool  # noqa: E402

#: seeds of the pairs made from D_syn and from the evaluation objects (any fixed values: every set shares them)
PAIR_SEED, OBJECT_SEED = 1234, 777


def view_features(meshes: list, pair_config, dense, count: int, seed: int, split: str) -> list[np.ndarray]:
    """The dense FPFH (points, F) of the observed partial view of each of ``count`` pairs of ``meshes``."""
    from autosynth.registration.pairs.datasets import PairDataset

    ds = PairDataset(meshes, pair_config, seed, split=split, features=dense)
    return [ds.pair(i).features[1] for i in range(count)]


def coverage(syn: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(cover, reach): mean nearest-neighbour distance from ``ref`` to ``syn`` and from ``syn`` to ``ref``."""
    from scipy.spatial import cKDTree

    return float(cKDTree(syn).query(ref)[0].mean()), float(cKDTree(ref).query(syn)[0].mean())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--accuracy", required=True, type=Path, action="append",
                    help="a results JSON written by table4_fitness.py (repeat to pool the sets of several)")
    ap.add_argument("--models", action="append", default=[], metavar="DATASET=FOLDER",
                    help="the BOP models folder of an evaluation dataset (a reference set of views)")
    ap.add_argument("--shapes", type=int, default=48, help="meshes of each policy (one training pair each)")
    ap.add_argument("--views", type=int, default=128, help="views of the target and of each dataset's objects")
    ap.add_argument("--draws", type=int, default=4000)
    ap.add_argument("--key", default="fpfh_coverage")
    args = ap.parse_args(argv)
    from autosynth.config import load_preset
    from autosynth.fitness.registration import target_views
    from autosynth.fitness.settings import read_settings
    from autosynth.policy import as_policy
    from autosynth.registration.learned import models
    from autosynth.registration.pairs.meshes import load_mesh_file, normalise_mesh
    from autosynth.synth import generate_meshes

    acc_doc = pool([json.loads(p.read_text()) for p in args.accuracy])
    pols, preset = acc_doc["policies"], acc_doc["preset"]
    cfg = load_preset(preset, ["threads=1", "fitness.score=registration", f"fitness.registration.views={args.views}"])
    s = read_settings(cfg, None)
    dense = models.dense_features_for(dict(s.registration.net_config))
    if dense is None:
        raise SystemExit(f"preset {preset}: registration.{s.registration.net} reads no dense FPFH (features: fpfh_dense)")
    m, limit_start, t0 = machine(), matmul_reference(), time.perf_counter()
    refs = {"bunny": np.concatenate([v.features[1] for v in target_views(s, dense)])}
    for spec in args.models:
        name, _, folder = spec.partition("=")
        files = sorted(Path(folder).glob("*.ply"))
        if not files:
            raise SystemExit(f"--models {spec}: no .ply models in {folder}")
        meshes = [normalise_mesh(load_mesh_file(f), what=str(f)) for f in files]
        refs[name] = np.concatenate(view_features(meshes, s.registration.pair_config, dense, args.views, OBJECT_SEED,
                                                  "fitness-target"))
    values: dict[str, dict[str, float]] = {}
    for n, labels in pols.items():
        t1 = time.perf_counter()
        meshes = [normalise_mesh(g, what=f"policy {labels} shape {i}") for i, g in enumerate(
            generate_meshes(as_policy(labels), args.shapes, 0, space=s.space, union=s.union))]
        views = view_features(meshes, s.registration.pair_config, dense, args.shapes, PAIR_SEED, "train")
        syn, half = np.concatenate(views), len(views) // 2
        rec = {"spread": coverage(np.concatenate(views[:half]), np.concatenate(views[half:]))[0]}
        for r, f in refs.items():
            rec[f"cover_{r}"], rec[f"reach_{r}"] = coverage(syn, f)
        values[n] = rec
        print(f"{n} ({time.perf_counter() - t1:.0f} s): " + ", ".join(f"{k} {v:.2f}" for k, v in rec.items()), flush=True)
    names = list(pols)
    res = {"machine": m, "preset": preset, "accuracy_from": [str(p) for p in args.accuracy], "policies": pols,
           "shapes": args.shapes, "views": args.views, "references": {r: int(len(f)) for r, f in refs.items()},
           "values": values}
    defs = list(next(iter(values.values())))
    res["datasets"], rows = correlations({d: {n: values[n][d] for n in names} for d in defs}, names,
                                         acc_doc["datasets"], args.draws)
    res["seconds"] = time.perf_counter() - t0
    res["machine_limit"] = {"start": limit_start, "end": matmul_reference()}
    cmd = "python experiments/fpfh_coverage.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"## Table 4 for D_syn's coverage of the features the network sees, on the {len(names)} sets", "",
             f"Measured on {machine_line(m)}; {describe(limit_start)} at the start, "
             f"{describe(res['machine_limit']['end'])} at the end; {res['seconds']:.0f} s in all. Command:", "",
             "```", cmd, "```", "",
             f"{args.shapes} meshes per policy, one training pair each (the `{preset}` preset's pairs and dense "
             f"FPFH); references: {', '.join(f'{r} ({len(f)} points of {args.views} views)' for r, f in refs.items())}. "
             "`cover_R`: mean distance from R's view features to the nearest D_syn one; `reach_R`: from D_syn's to "
             "the nearest R one; `spread`: D_syn's second half to its first (never sees a target). Spearman over "
             "the sets (rho < 0: lower value, better registration); interval: sets resampled; p: one-sided "
             "permutation.", "",
             md_table(["definition", "dataset", "metric", "rho [95% over sets]", "p (order)"], rows)]
    save_json(args.key, res)
    write_section(args.key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
