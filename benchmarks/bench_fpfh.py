"""FPFH: the Numba kernel (`autosynth.geometry.fpfh`) against Open3D's compute_fpfh_feature.

    PYTHONPATH=src python benchmarks/bench_fpfh.py [--repeats 15] [--pairs 12]

One thread throughout (Open3D's TBB pool limited to 1 thread, torch 1 thread; the kernel
is serial), on the shared machine, so every comparison interleaves the two forms call by
call (the order alternating) and reports medians of wall-clock and CPU time:

* Histograms alone, on 1000 and 4000 points of the Stanford bunny (unit sphere, normals
  by Open3D, oriented outwards), at most 100 neighbours: 1000 points with radius 0.3
  (the learned features' feature radius for an object of radius 1; about 60
  neighbours), 4000 points with radius 0.15 (the same neighbourhood size, as the
  features' voxel thinning keeps it) and with radius 0.3 (about 400 points per ball,
  every row capped at 100: the kernel's worst case). Seconds per call and the
  agreement (largest difference, share of bit-identical rows).
* Training pairs of the ``--preset`` (default ``cpu``) with the dense features of
  ``features: fpfh_dense`` (`PairDataset` with `models.DenseFeatures`, as
  benchmarks/profile_steps.py builds it): seconds per pair with
  ``DenseFeatures(impl="open3d")`` (before) and ``impl="numba"`` (after), the same pairs
  without features (what the features cost), and how far apart the two forms' float32
  features are.
* The machine's dense matmul rate and load average at the start and the end
  (`machine_limit`).

Writes ``benchmarks/results/bench_fpfh.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / "src"))  # after PYTHONPATH: benchmark another tree with PYTHONPATH=OTHER/src
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine_limit import describe, matmul_reference  # noqa: E402


def _timed(fn) -> tuple[float, float, object]:
    c, t = time.process_time(), time.perf_counter()
    out = fn()
    return time.perf_counter() - t, time.process_time() - c, out


def _summary(wall: dict, cpu: dict) -> dict:
    med = {k: float(np.median(v)) for k, v in wall.items()}
    cmed = {k: float(np.median(v)) for k, v in cpu.items()}
    return {"open3d_s": med["open3d"], "numba_s": med["numba"], "speedup": med["open3d"] / med["numba"],
            "open3d_cpu_s": cmed["open3d"], "numba_cpu_s": cmed["numba"], "speedup_cpu": cmed["open3d"] / cmed["numba"],
            "repeats": len(wall["open3d"])}


def _bunny(n: int, seed: int = 0):
    from autosynth._o3d import o3d
    from autosynth.geometry.meshio import load_object
    from autosynth.paths import resolve_data_path

    pts = np.asarray(load_object(resolve_data_path("data:stanford_bunny/bun_zipper_res2.ply")).points, dtype=np.float64)
    pts = pts[np.random.default_rng(seed).permutation(len(pts))[:n]]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.12, max_nn=30))
    nrm = np.asarray(pcd.normals).copy()
    nrm[np.einsum("ij,ij->i", nrm, pts - pts.mean(0)) < 0] *= -1.0
    return pts, nrm


def bench_kernel(n: int, repeats: int, radius: float = 0.3, max_nn: int = 100) -> dict:
    from autosynth.geometry import fpfh as F

    pts, nrm = _bunny(n)
    forms = {"open3d": lambda: F.fpfh_open3d(pts, nrm, radius, max_nn), "numba": lambda: F.fpfh(pts, nrm, radius, max_nn)}
    out = {k: f() for k, f in forms.items()}  # warm-up (Numba's cache, Open3D's first call)
    wall: dict = {k: [] for k in forms}
    cpu: dict = {k: [] for k in forms}
    for r in range(repeats):
        for k in (("open3d", "numba") if r % 2 == 0 else ("numba", "open3d")):
            w, c, _ = _timed(forms[k])
            wall[k].append(w)
            cpu[k].append(c)
    nb = F.hybrid_neighbours(pts, radius, max_nn)
    res = _summary(wall, cpu)
    res.update(points=n, radius=radius, max_nn=max_nn, mean_neighbours=float(np.diff(nb.indptr).mean()),
               capped_rows=float((np.diff(nb.indptr) == max_nn - 1).mean()),
               max_abs_diff=float(np.abs(out["numba"] - out["open3d"]).max()),
               bit_identical_rows=float((out["numba"] == out["open3d"]).all(1).mean()))
    return res


def bench_pairs(preset: str, pairs: int) -> dict:
    import dataclasses

    from bench_registration import _meshes

    from autosynth.config import load_preset
    from autosynth.registration.learned import models
    from autosynth.registration.pairs.datasets import PairDataset
    from autosynth.registration.pairs.make import PairConfig

    reg = load_preset(preset)["registration"]
    pcfg = PairConfig.from_config(reg["pairs"])
    ncfg = models.net_config("bpnet", reg["bpnet"])
    dense = models.dense_features_for(ncfg)
    if dense is None:
        raise SystemExit(f"preset {preset}: registration.bpnet.features is not fpfh_dense, no dense features to time")
    ds = {k: PairDataset(_meshes(), pcfg, 0, features=dataclasses.replace(dense, impl=k)) for k in ("open3d", "numba")}
    plain = PairDataset(_meshes(), pcfg, 0)
    forms = ("open3d", "numba", "none")
    wall: dict = {k: [] for k in forms}
    cpu: dict = {k: [] for k in forms}
    diffs, equal = [], []
    for k in forms[:2]:  # warm-up
        ds[k][10**6]
    plain[10**6]
    for i in range(pairs):
        feats = {}
        order = forms if i % 2 == 0 else forms[::-1]
        for k in order:
            if k == "none":
                w, c, _ = _timed(lambda: plain[i])
            else:
                w, c, item = _timed(lambda: ds[k][i])
                feats[k] = (item["source_features"].numpy(), item["target_features"].numpy())
            wall[k].append(w)
            cpu[k].append(c)
        for a, b in zip(feats["open3d"], feats["numba"]):
            diffs.append(float(np.abs(a - b).max()))
            equal.append(float((a == b).mean()))
    res = _summary(wall, cpu)
    none, none_cpu = float(np.median(wall["none"])), float(np.median(cpu["none"]))
    res.update(preset=preset, pairs=pairs, points=[pcfg.source_points, pcfg.target_points], source_dense=pcfg.source_dense,
               feature_radii=list(dense.radii), without_features_s=none, without_features_cpu_s=none_cpu,
               features_open3d_s=res["open3d_s"] - none, features_numba_s=res["numba_s"] - none,
               features_speedup=(res["open3d_s"] - none) / max(res["numba_s"] - none, 1e-9),
               features_share_before=(res["open3d_s"] - none) / res["open3d_s"],
               features_share_after=(res["numba_s"] - none) / res["numba_s"],
               features_max_abs_diff=max(diffs), features_equal_share=float(np.mean(equal)))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15, help="timed calls per form and cloud size")
    ap.add_argument("--pairs", type=int, default=12, help="timed pairs per form")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_fpfh.json"))
    args = ap.parse_args(argv)
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning)
    import torch

    from autosynth._o3d import o3d
    from autosynth.io import provenance, relative_paths, write_json

    torch.set_num_threads(1)
    o3d.utility.set_max_threads(1)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    lim = matmul_reference()
    print(describe(lim), flush=True)
    res: dict = {"threads": 1, "machine_limit": lim, "kernel": {}}
    for n, radius in ((1000, 0.3), (4000, 0.15), (4000, 0.3)):
        r = bench_kernel(n, args.repeats, radius)
        res["kernel"][f"{n}_r{radius}"] = r
        print(f"FPFH {n} points, radius {radius} ({r['mean_neighbours']:.0f} neighbours, {100 * r['capped_rows']:.0f}% "
              "capped at 100): "
              f"Open3D {1e3 * r['open3d_s']:.1f} ms, kernel {1e3 * r['numba_s']:.1f} ms, {r['speedup']:.1f}x "
              f"(CPU time {r['speedup_cpu']:.1f}x); max diff {r['max_abs_diff']:.1e}, "
              f"{100 * r['bit_identical_rows']:.0f}% rows bit-identical", flush=True)
    p = bench_pairs(args.preset, args.pairs)
    res["pairs"] = p
    print(f"{args.preset} training pair with dense features: before {1e3 * p['open3d_s']:.0f} ms, after "
          f"{1e3 * p['numba_s']:.0f} ms, {p['speedup']:.2f}x (CPU time {p['speedup_cpu']:.2f}x); without features "
          f"{1e3 * p['without_features_s']:.0f} ms: the features {1e3 * p['features_open3d_s']:.0f} -> "
          f"{1e3 * p['features_numba_s']:.0f} ms ({p['features_speedup']:.1f}x), {100 * p['features_share_before']:.0f}% -> "
          f"{100 * p['features_share_after']:.0f}% of a pair; float32 features: max diff {p['features_max_abs_diff']:.1e}, "
          f"{100 * p['features_equal_share']:.3f}% equal", flush=True)
    res["machine_limit_end"] = {"load_average": list(os.getloadavg())}
    res["args"] = vars(args)
    res["provenance"] = provenance(kind="benchmark", name="bench_fpfh")
    write_json(args.out, relative_paths(res))
    print(f"wrote {os.path.relpath(args.out, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
