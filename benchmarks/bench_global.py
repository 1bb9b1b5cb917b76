"""Global registration baselines (TEASER++, Super4PCS, PPF) next to ICP / FGR / RANSAC.

Part 1, timing (always): seconds per pair with ``N`` = 1k and 5k points in both clouds,
on the LM-O ape (obj 1, metres): the source is sampled on the whole model, the target is
an independent sample of the posed model cut by a random plane to 60% of its points.
Success = rotation < 2 deg and translation < 1% of the diameter. Runtimes are also given
as a ratio to ICP measured in the same run.

Part 3, ``--super4pcs-scaling``: Super4PCS's pair extraction (pairs at 0.6 d +- 0.02 d)
on N = 1k / 5k / 20k points of the ape, all pairs (``brute``) against the grid shell query
(``grid``), checked identical; and Super4PCS seconds per registration pair (60% cut) at
those N with either pair search, same poses.

Part 2, ``--sweep``: the documented success rates (README "Global registration
baselines"): TEASER++ on 100 known correspondences with 0 / 50 / 90% outliers; every
global method on full pairs, 60% cuts and camera depth views, and TEASER++ from clouds
with 0 / 50% outlier points in the target (min_score 0.3 there: half the target cannot
be explained). "silent" = a wrong pose not flagged ``failed``.

    PYTHONPATH=src python benchmarks/bench_global.py [--pairs 2] [--sweep --sweep-pairs 10]

The JSON carries the machine's dense matmul rate at the start (``machine_limit``, before the
timings) and at the end (``machine_limit_end``), as every benchmark here does.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from autosynth.eval.metrics import pose_errors
from autosynth.io import provenance, relative_paths, write_json
from autosynth.paths import REPO_ROOT
from autosynth.registration.base import get_method
from autosynth.registration.baselines import teaser as TE

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(REPO_ROOT))  # the test helpers' case builder: tests/support/cases.py
from bench_baselines import ROWS  # noqa: E402  (one list of methods for both benchmarks)

from tests.support.cases import make_case, make_correspondences, success  # noqa: E402

GLOBAL = [r for r in ROWS if r[1] in ("ransac", "teaser", "super4pcs", "ppf", "ppf-opencv")]


def _run(method, cases):
    secs, ok, rot, failed = [], [], [], []
    for c in cases:
        t0 = time.perf_counter()
        res = method.register(c.source, c.target)
        secs.append(time.perf_counter() - t0)
        r, _ = pose_errors(res.pose, c.T)
        rot.append(r)
        ok.append(success(res.pose, c) and not res.failed)
        failed.append(bool(res.failed))
    silent = [not o and not f for o, f in zip(ok, failed)]  # a wrong pose not flagged as failed
    return {"pairs": len(cases), "success": float(np.mean(ok)), "flagged_failed": float(np.mean(failed)),
            "silent_wrong": float(np.mean(silent)),
            "median_rot_err_deg": float(np.median(rot)), "seconds_per_pair": float(np.mean(secs))}


def timing(pairs: int) -> dict:
    out = {}
    for n in (1000, 5000):
        cases = [make_case(1000 + i, "cut", source_points=n, target_points=n, overlap=0.6) for i in range(pairs)]
        rows = {}
        for label, spec, kw in ROWS:
            rows[label] = {"spec": spec, **_run(get_method(spec, **kw), cases)}
        base = rows["ICP"]["seconds_per_pair"]
        for v in rows.values():
            v["time_vs_icp"] = v["seconds_per_pair"] / base
        out[str(n)] = rows
    return out


def sweep(pairs: int) -> dict:
    out: dict = {"teaser_correspondences": {}}
    for ratio in (0.0, 0.5, 0.9):
        ok = 0
        secs = []
        for s in range(pairs):
            a, b, T, d = make_correspondences(s, 100, ratio, 0.005)
            t0 = time.perf_counter()
            sol = TE.solve_correspondences(a, b, 0.01 * d)
            secs.append(time.perf_counter() - t0)
            r, t = pose_errors(sol.T, T)
            ok += r < 2.0 and t < 0.01 * d
        out["teaser_correspondences"][f"outliers {int(ratio * 100)}%"] = {
            "pairs": pairs, "success": ok / pairs, "seconds_per_pair": float(np.mean(secs))}
    settings = {
        "full": dict(kind="full"),
        "cut 60%": dict(kind="cut", overlap=0.6),
        "depth view": dict(kind="render"),
    }
    for name, kw in settings.items():
        cases = [make_case(s, **kw) for s in range(pairs)]
        for label, spec, mkw in GLOBAL:
            out.setdefault(name, {})[label] = _run(get_method(spec, **mkw), cases)
    for ratio in (0.0, 0.5):  # outlier points in the target: at most 1 - ratio can be explained
        cases = [make_case(s, "full", outliers=ratio) for s in range(pairs)]
        out.setdefault("teaser_cloud_outliers", {})[f"outliers {int(ratio * 100)}%"] = _run(
            get_method("teaser", min_score=0.3), cases)
    return out


def super4pcs_scaling(sizes=(1000, 5000, 20000), pairs: int = 2, brute_max: int = 20000) -> dict:
    from autosynth.registration.baselines import features as F
    from autosynth.registration.baselines import super4pcs as S4

    out: dict = {"pair_extraction": {}, "registration": {}}
    for n in sizes:
        c = make_case(7, "full", source_points=n, target_points=100)
        d = F.diameter(c.source)
        row = {}
        res = {}
        for meth in ("brute", "grid") if n <= brute_max else ("grid",):
            t0 = time.perf_counter()
            res[meth] = S4.pairs_at_distance(c.source, 0.6 * d, 0.02 * d, method=meth)
            row[f"{meth}_seconds"] = time.perf_counter() - t0
        row["pairs"] = int(len(res["grid"]))
        row["same"] = bool(np.array_equal(res["brute"], res["grid"])) if "brute" in res else None
        out["pair_extraction"][str(n)] = row
        print(f"pairs at 0.6d+-0.02d, N={n}: {row}", flush=True)
    for n in sizes:
        cases = [make_case(1000 + i, "cut", source_points=n, target_points=n, overlap=0.6) for i in range(pairs)]
        row = {}
        poses = {}
        for meth in ("brute", "grid"):
            m = get_method("super4pcs", pair_search=meth)
            poses[meth] = []
            secs = []
            for c in cases:
                t0 = time.perf_counter()
                poses[meth].append(m.register(c.source, c.target).pose)
                secs.append(time.perf_counter() - t0)
            row[f"{meth}_seconds_per_pair"] = float(np.mean(secs))
        row["same_poses"] = bool(all(np.allclose(a, b, atol=1e-9) for a, b in zip(poses["brute"], poses["grid"])))
        row["success"] = float(np.mean([success(p, c) for p, c in zip(poses["grid"], cases)]))
        out["registration"][str(n)] = row
        print(f"super4pcs registration, N={n}: {row}", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=2, help="pairs per size in the timing table")
    ap.add_argument("--sweep", action="store_true", help="also measure the documented success rates")
    ap.add_argument("--sweep-pairs", type=int, default=10, help="pairs per sweep setting")
    ap.add_argument("--super4pcs-scaling", action="store_true", help="only part 3 (Super4PCS pair search scaling)")
    ap.add_argument("--sizes", default="1000,5000,20000", help="point counts of part 3")
    ap.add_argument("--brute-max", type=int, default=20000, help="part 3: skip the all-pairs extraction above "
                    "this many points (its N^2 distances take minutes at 20k on a loaded machine)")
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "global.json"))
    a = ap.parse_args(argv)
    if a.super4pcs_scaling:
        res = super4pcs_scaling(tuple(int(x) for x in a.sizes.split(",")), a.pairs, a.brute_max)
        out = a.out if a.out != ap.get_default("out") else str(REPO_ROOT / "benchmarks" / "results"
                                                               / "global_super4pcs.json")
        from machine_limit import matmul_reference  # the machine's own matmul rate, this run
        write_json(out, relative_paths({**res, "object": "bop_lmo obj_000001 (ape)",
                                        "machine_limit": matmul_reference(), "provenance": provenance(benchmark="bench_global", argv=sys.argv[1:])}))
        print(f"wrote {out}")
        return
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run

    limit = matmul_reference()  # at the start, before the timings it is read against
    res = {"timing": timing(a.pairs)}
    print(f"{'points':<8}{'method':<16}{'success':>8}{'failed':>8}{'silent':>8}{'med. rot err':>14}{'s / pair':>10}"
          f"{'x ICP':>8}")
    for n, rows in res["timing"].items():
        for label, v in rows.items():
            print(f"{n:<8}{label:<16}{v['success']:>8.2f}{v['flagged_failed']:>8.2f}{v['silent_wrong']:>8.2f}"
                  f"{v['median_rot_err_deg']:>13.2f}°"
                  f"{v['seconds_per_pair']:>10.3f}{v['time_vs_icp']:>8.1f}")
    if a.sweep:
        res["sweep"] = sweep(a.sweep_pairs)
        print(f"\n{'setting':<24}{'method':<16}{'success':>8}{'failed':>8}{'silent':>8}{'s / pair':>10}")
        for setting, rows in res["sweep"].items():
            for label, v in rows.items():
                print(f"{setting:<24}{label:<16}{v['success']:>8.2f}{v.get('flagged_failed', float('nan')):>8.2f}"
                      f"{v.get('silent_wrong', float('nan')):>8.2f}{v['seconds_per_pair']:>10.3f}")
    write_json(a.out, relative_paths({**res, "object": "bop_lmo obj_000001 (ape)",
                       "success": "rotation < 2 deg and translation < 1% of the diameter, not flagged failed",
                       "machine_limit": limit, "machine_limit_end": matmul_reference(),
                       "provenance": provenance(benchmark="bench_global", argv=sys.argv[1:])}))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
