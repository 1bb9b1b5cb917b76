"""Seconds per evaluated instance for each metric, on BOP scenes the writer renders.

VSD dominates: it needs the model's depth at the estimated and the GT pose. The
library batches that rendering: one Open3D RaycastingScene per model (built once), the
rays of all poses of an image (every method's estimate and the GT) cast in one call,
and only rays inside each pose's projected bounding box. The baseline renders each
pose separately with a full-image scene rebuilt per call (what a straightforward port
of the BOP toolkit's renderer loop does), then computes VSD on the full image.

    PYTHONPATH=src python benchmarks/bench_eval.py [--images 4] [--methods 4]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time

import numpy as np
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.bop import BopDataset
from autosynth.eval import metrics as M
from autosynth.eval.render_bop import SceneOptions, write_scenes
from autosynth.geometry.raycast import paste, union_box
from autosynth.geometry.render import render_depth
from autosynth.io import provenance, relative_paths, write_json
from autosynth.paths import REPO_ROOT, shared_data_dir


def perturb(T, r, deg=5.0, m=0.01):
    P = T.copy()
    P[:3, :3] = Rotation.from_rotvec(r.normal(size=3) * np.radians(deg)).as_matrix() @ T[:3, :3]
    P[:3, 3] += r.normal(size=3) * m
    return P


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=4, help="images (one scene, 4 LM-O objects each)")
    ap.add_argument("--methods", type=int, default=4, help="estimates per instance (as if from N methods)")
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "eval.json"))
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        write_scenes(tmp, "lmo", shared_data_dir() / "bop_lmo" / "models", 1, a.images, seed=0,
                     options=SceneOptions(occluders=1))
        ds = BopDataset(tmp, "lmo")
        r = seeding.rng(0, "bench")
        work = []
        for s, im in ds.images():
            cam, _ = ds.camera(s, im)
            depth = ds.depth(s, im)
            gts = ds.target_gts(s, im)
            for g in gts:
                _ = ds.model(g.obj_id).renderer  # build scenes and trees outside the timings (once per model)
                _ = ds.model(g.obj_id).kdtree
            work.append((cam, depth, gts, [[perturb(g.pose, r) for _ in range(a.methods)] for g in gts]))
        n_inst = sum(len(w[2]) for w in work) * a.methods  # evaluated (estimate, instance) pairs
        t = {}

        def timed(name, fn):
            t0 = time.perf_counter()
            fn()
            t[name] = (time.perf_counter() - t0) / n_inst

        def each(fn):
            def run():
                for cam, _depth, gts, ests in work:
                    for g, es in zip(gts, ests):
                        m = ds.model(g.obj_id)
                        for e in es:
                            fn(cam, m, g, e)
            return run

        timed("re+te", each(lambda cam, m, g, e: M.pose_errors(e, g.pose)))
        timed("ADD", each(lambda cam, m, g, e: M.add(e, g.pose, m.eval_points)))
        timed("ADD-S", each(lambda cam, m, g, e: M.adi(e, g.pose, m.eval_points, m.kdtree)))
        timed("MSSD", each(lambda cam, m, g, e: M.mssd(e, g.pose, m.eval_points, m.symmetries)))
        timed("MSPD", each(lambda cam, m, g, e: M.mspd(e, g.pose, cam.K, m.eval_points, m.symmetries)))

        vals_batched, vals_naive = [], []

        def vsd_batched():
            for cam, depth, gts, ests in work:
                for g, es in zip(gts, ests):
                    m = ds.model(g.obj_id)
                    crops = m.renderer.render(np.stack([g.pose, *es]), cam)
                    for ce in crops[1:]:
                        box = union_box(ce, crops[0])
                        u0, v0, u1, v1 = box
                        vals_batched.append(M.vsd(depth[v0:v1, u0:u1], paste(ce, box), paste(crops[0], box), cam.K,
                                                  m.diameter, offset=(u0, v0)))

        def vsd_naive():
            for cam, depth, gts, ests in work:
                for g, es in zip(gts, ests):
                    m = ds.model(g.obj_id)
                    for e in es:
                        dg, _ = render_depth([m.mesh], [g.pose], cam)
                        de, _ = render_depth([m.mesh], [e], cam)
                        vals_naive.append(M.vsd(depth, de, dg, cam.K, m.diameter))

        timed("VSD (batched)", vsd_batched)
        timed("VSD (per-pose full image)", vsd_naive)
        diff = float(np.abs(np.array(vals_batched) - np.array(vals_naive)).max())
    same = diff < 1e-2  # step costs: a pixel at a threshold may flip with float32 ray precision
    ratio = t["VSD (per-pose full image)"] / t["VSD (batched)"]
    print(f"{n_inst} (estimate, instance) pairs over {a.images} images of 640x480, {a.methods} estimates/instance")
    print(f"{'metric':<28}{'ms / instance':>14}")
    for k, v in t.items():
        print(f"{k:<28}{v * 1e3:>14.2f}")
    print(f"VSD batching speed-up: {ratio:.1f}x (max |VSD batched - per-pose| = {diff:.2g})")
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run
    write_json(a.out, relative_paths({"seconds_per_instance": t, "vsd_speedup": ratio, "vsd_max_abs_diff": diff, "vsd_agree": same,
                       "pairs": n_inst, "images": a.images, "estimates_per_instance": a.methods,
                       "machine_limit": matmul_reference(), "provenance": provenance(benchmark="bench_eval", argv=sys.argv[1:])}))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
