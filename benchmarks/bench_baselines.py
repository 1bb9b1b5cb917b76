"""Runtime per pair and success rate of the classical baselines on synthetic pairs.

Pairs come from real LM-O meshes (ape, cat, duck; metres): the source is 2048 points
sampled on the model, the target the model under a random rigid transform, either
``clean`` (the same points) or ``partial`` (a fresh sampling, its camera-facing half,
1 mm Gaussian noise). Success = rotation error < 5 deg and translation error < 1 cm.

Rows are method names from the registration registry with per-method kwargs; to add a
method (a learned one, say) append to ``ROWS``. Seconds per pair of the global methods at
1k and 5k points are in ``benchmarks/bench_global.py``. Runtimes are also
given as a ratio to ICP measured in the same run.

    PYTHONPATH=src python benchmarks/bench_baselines.py [--pairs 6]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.bop import load_ply_mesh
from autosynth.eval.metrics import pose_errors
from autosynth.io import provenance, relative_paths, write_json
from autosynth.paths import REPO_ROOT, shared_data_dir
from autosynth.registration.base import get_method

#: (label, registry spec, kwargs). Append rows for new methods.
ROWS: list[tuple[str, str, dict]] = [
    ("ICP", "icp", {}),
    ("FGR(FPFH)", "fgr", {}),
    ("RANSAC(FPFH)", "ransac", {}),
    ("TEASER++(FPFH)", "teaser", {}),
    ("Super4PCS", "super4pcs", {}),
    ("PPF voting + ICP", "ppf", {}),
]
try:  # OpenCV's PPF next to ours when the optional extra `opencv` is installed
    import cv2

    if hasattr(cv2, "ppf_match_3d"):
        ROWS.append(("PPF (OpenCV) + ICP", "ppf-opencv", {}))
except ImportError:
    pass
OBJECTS = (1, 6, 9)


def make_pairs(n: int, setting: str, seed: int = 0):
    out = []
    for o in OBJECTS:
        v, f = load_ply_mesh(shared_data_dir() / "bop_lmo" / "models" / f"obj_{o:06d}.ply")
        mesh = trimesh.Trimesh(v * 1e-3, f, process=False)
        for i in range(n):
            r = seeding.rng(seed, setting, o, i)
            src = trimesh.sample.sample_surface(mesh, 2048, seed=seeding.rng(seed, "src", o, i))[0]
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=r).as_matrix()
            T[:3, 3] = r.uniform(-0.05, 0.05, 3) + [0, 0, 0.7]
            if setting == "clean":
                tgt = src @ T[:3, :3].T + T[:3, 3]
            else:
                p = trimesh.sample.sample_surface(mesh, 4096, seed=seeding.rng(seed, "tgt", o, i))[0]
                tgt = p @ T[:3, :3].T + T[:3, 3]
                tgt = tgt[tgt[:, 2] < np.median(tgt[:, 2])] + r.normal(0, 1e-3, (2048, 3))
            out.append((np.asarray(src), tgt, T))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=6, help="pairs per object and setting")
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "baselines.json"))
    a = ap.parse_args(argv)
    results = {}
    for setting in ("clean", "partial"):
        pairs = make_pairs(a.pairs, setting)
        for label, spec, kw in ROWS:
            m = get_method(spec, **kw)
            secs, ok, rot = [], [], []
            for src, tgt, T in pairs:
                t0 = time.perf_counter()
                res = m.register(src, tgt)
                secs.append(time.perf_counter() - t0)
                re_, te_ = pose_errors(res.pose, T)
                rot.append(re_)
                ok.append(re_ < 5.0 and te_ < 0.01)
            results.setdefault(setting, {})[label] = {
                "spec": spec, "kwargs": kw, "pairs": len(pairs), "success": float(np.mean(ok)),
                "median_rot_err_deg": float(np.median(rot)), "seconds_per_pair": float(np.mean(secs))}
        base = results[setting]["ICP"]["seconds_per_pair"]
        for v in results[setting].values():
            v["time_vs_icp"] = v["seconds_per_pair"] / base
    print(f"{'setting':<9}{'method':<15}{'success':>8}{'med. rot err':>14}{'s / pair':>10}{'x ICP':>8}")
    for setting, rows in results.items():
        for label, v in rows.items():
            print(f"{setting:<9}{label:<15}{v['success']:>8.2f}{v['median_rot_err_deg']:>13.2f}°"
                  f"{v['seconds_per_pair']:>10.3f}{v['time_vs_icp']:>8.1f}")
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run
    write_json(a.out, relative_paths({"results": results, "objects": list(OBJECTS), "pairs_per_object": a.pairs,
                       "success": "rotation < 5 deg and translation < 1 cm",
                       "machine_limit": matmul_reference(), "provenance": provenance(benchmark="bench_baselines", argv=sys.argv[1:])}))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
