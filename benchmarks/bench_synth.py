"""Throughput of D_syn(P) generation against a naive per-shape mesh pipeline.

Measures shapes/s and points/s at P points per shape for the full-range policy and a
mid policy (all labels 4, up to 3 primitives, truncation probability 1/2):

* ``naive``: per shape and primitive, create the trimesh primitive from scratch
  (trimesh.creation / convex hull), cut it with ``Trimesh.slice_plane(cap=True)``,
  transform, concatenate, normalise and ``trimesh.sample.sample_surface`` it;
* ``mesh path``: our `build_mesh` (cached unit meshes, capped cut) + sample_surface;
* ``point path``: our `generate_points` (no meshes), 1 process and 2 worker processes.

The naive and mesh paths run on the same shape specs as the point path. Methods run in
interleaved rounds and the best time of each is kept; wall-clock and CPU time (this
process only, so not for the 2-worker row) are both reported, since on a shared machine
wall time depends on other jobs. Ratios are against ``naive`` measured in the same run.
The worker server is started before timing (about 1 s, once per process).
Writes benchmarks/results/bench_synth.json.

    python benchmarks/bench_synth.py [--shapes 600] [--naive-shapes 60] [--points 1024] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import trimesh

from autosynth import seeding
from autosynth.geometry.surface_sampling import normalise_unit_sphere
from autosynth.geometry.transforms import Transform
from autosynth.io import provenance, relative_paths, write_json
from autosynth.policy import Policy
from autosynth.synth import build_mesh, generate_points, sample_shape_spec

PHI = (1 + 5 ** 0.5) / 2


def _naive_primitive(kind: str) -> trimesh.Trimesh:
    """Create a unit primitive from scratch each time (no caching)."""
    if kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    elif kind == "cuboid":
        m = trimesh.creation.box(extents=(1, 1, 1))
    elif kind == "cone":
        m = trimesh.creation.cone(radius=0.5, height=1.0, sections=64)
        m.apply_translation((0, 0, -0.5))
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=64)
    elif kind == "torus":
        m = trimesh.creation.torus(major_radius=0.35, minor_radius=0.15, major_sections=64, minor_sections=24)
    else:
        if kind == "tetrahedron":
            v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
        elif kind == "octahedron":
            v = np.vstack([np.eye(3), -np.eye(3)])
        elif kind == "icosahedron":
            v = trimesh.creation.icosahedron().vertices
        else:
            ip = 1 / PHI
            v = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
            for a in (-1, 1):
                for b in (-1, 1):
                    v += [[0, a * ip, b * PHI], [a * ip, b * PHI, 0], [a * PHI, 0, b * ip]]
            v = np.array(v, float)
        m = trimesh.convex.convex_hull(v)
        lo, hi = m.bounds
        m.apply_translation(-(lo + hi) / 2)
        m.apply_scale(1 / (hi - lo).max())
    return m


def naive_shape(spec: dict, n: int, rng: np.random.Generator) -> np.ndarray:
    parts = []
    for p in spec["primitives"]:
        m = _naive_primitive(p["type"])
        tr = p["truncation"]
        if tr:
            nrm = np.asarray(tr["normal"])
            m = m.slice_plane(plane_origin=nrm * tr["offset"], plane_normal=-nrm, cap=True)
            if len(m.faces) == 0:
                continue
        m.apply_transform(Transform.from_dict(p).matrix)
        parts.append(m)
    mesh = trimesh.util.concatenate(parts)
    c, s = normalise_unit_sphere(mesh.vertices)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
    return ((pts - c) / s).astype(np.float32)


def _time(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process); the CPU figure is robust to other
    jobs on a shared machine but excludes worker processes."""
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", type=int, default=600, help="shapes per point-path measurement")
    ap.add_argument("--naive-shapes", type=int, default=60, help="shapes per naive/mesh-path measurement")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved repetitions; the best time of each is kept")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_synth.json"))
    a = ap.parse_args()
    P = a.points
    policies = {"full-range": Policy.full_range(), "mid": Policy.from_labels("4,4,4,4,4,4,4,4,4,2,4")}
    rows = []
    generate_points(policies["mid"], 4, 64, 0)  # warm the primitive caches
    generate_points(policies["mid"], 4, 64, 0, workers=2)  # start the worker server (about 1 s, once)
    for name, pol in policies.items():
        specs = [sample_shape_spec(pol, seeding.rng(a.seed, i)) for i in range(a.naive_shapes)]
        prims = np.mean([len(s["primitives"]) for s in specs])
        methods = {
            "naive (trimesh create+slice_plane+sample_surface)": (
                a.naive_shapes, lambda: [naive_shape(s, P, seeding.rng(1, i)) for i, s in enumerate(specs)]),
            "mesh path (build_mesh + sample_surface)": (
                a.naive_shapes, lambda: [trimesh.sample.sample_surface(build_mesh(s), P, seed=seeding.rng(1, i))
                                         for i, s in enumerate(specs)]),
            "point path, 1 process": (a.shapes, lambda: generate_points(pol, a.shapes, P, a.seed, workers=1)),
            "point path, 2 workers": (a.shapes, lambda: generate_points(pol, a.shapes, P, a.seed, workers=2)),
        }
        # interleaved rounds, best of each: robust to other jobs on a shared machine
        best = {m: (np.inf, np.inf) for m in methods}
        for _ in range(a.rounds):
            for m, (_n, fn) in methods.items():
                t, c = _time(fn)
                best[m] = (min(best[m][0], t), min(best[m][1], c))
        t_naive = best[next(iter(methods))]
        base, base_cpu = a.naive_shapes / t_naive[0], a.naive_shapes / t_naive[1]
        for method, (n, _) in methods.items():
            t, c = best[method]
            multi = "workers" in method
            rows.append({"policy": name, "labels": str(pol), "mean_primitives": round(float(prims), 2),
                         "method": method, "shapes": n, "points": P, "seconds": round(t, 4),
                         "cpu_seconds": None if multi else round(c, 4),
                         "shapes_per_s": round(n / t, 1), "points_per_s": round(n * P / t),
                         "speedup_vs_naive": round((n / t) / base, 2),
                         "cpu_shapes_per_s": None if multi else round(n / c, 1),
                         "cpu_speedup_vs_naive": None if multi else round((n / c) / base_cpu, 2)})
    w = max(len(r["method"]) for r in rows)
    print(f"{'policy':<11} {'method':<{w}} {'shapes/s':>9} {'Mpoints/s':>10} {'x naive':>8} {'CPU shapes/s':>13} "
          f"{'CPU x naive':>12}")
    for r in rows:
        cs = "-" if r["cpu_shapes_per_s"] is None else f"{r['cpu_shapes_per_s']:.1f}"
        cx = "-" if r["cpu_speedup_vs_naive"] is None else f"{r['cpu_speedup_vs_naive']:.2f}"
        print(f"{r['policy']:<11} {r['method']:<{w}} {r['shapes_per_s']:>9.1f} {r['points_per_s'] / 1e6:>10.3f} "
              f"{r['speedup_vs_naive']:>8.2f} {cs:>13} {cx:>12}")
    print(f"load average during the run: {__import__('os').getloadavg()}")
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run
    write_json(a.out, relative_paths({"benchmark": "bench_synth", "rows": rows, "args": vars(a),
                       "load_average": list(__import__("os").getloadavg()),
                       "machine_limit": matmul_reference(), "provenance": provenance(cpu_count=__import__("os").cpu_count())}))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
