"""The learned pose heads' correspondence RANSAC: the compiled overlap and the edge-length
prefilter against the einsum form they replaced.

    PYTHONPATH=src python benchmarks/bench_ransac.py [--cases 12] [--points 192] [--repeats 3]

`autosynth.registration.ransac.ransac_rigid` validates every hypothesis by the overlap of
the whole transformed source with the target (nearest target point within the inlier
distance). Until 2026-12-23 the nearest point came from the expanded squared distances
(``einsum`` over the 3 coordinates, then ``argmin``, then the exact distance of that point);
now a compiled exhaustive search (`autosynth.nn.compiled.search.nearest_sq_dist`) gives the exact
nearest squared distance; and since 2026-12-24 samples whose edge lengths rule out any fit
are dropped before Kabsch (`ransac._rigid_possible`), and a hypothesis's overlap search
stops once it cannot reach the best count so far (`nearest_sq_dist_bounded`). This runs
the four forms (einsum; compiled; compiled + filter; compiled + filter + bound, as
shipped) on the same cases of the size BPNet's head sees at
the `cpu` preset (``--points`` correspondences in the normalised frame, 85-97% of them
wrong, inlier distance 0.1, at most 20000 hypotheses, the confidence stop), interleaved
case by case (order alternating), one thread, and reports seconds per call (median over
``--repeats``), the ratios, and whether all four give the same pose, inlier count and
hypothesis count. The machine's dense matmul rate at the start and the end (`machine_limit`).

Writes ``benchmarks/results/ransac.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine_limit import describe, matmul_reference  # noqa: E402


def overlap_einsum(X: np.ndarray, T: np.ndarray, d2: float, need: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """The overlap as it was computed before the compiled kernel (the baseline; every row in full)."""
    T2 = (T**2).sum(-1)
    counts, sses = [], []
    for i in range(0, len(X), 64):
        x = X[i : i + 64]
        g = (x**2).sum(-1)[..., None] + T2 - 2.0 * np.einsum("hpi,qi->hpq", x, T)
        nn = g.argmin(axis=-1)
        r = ((x - T[nn]) ** 2).sum(-1)
        inl = r < d2
        counts.append(inl.sum(axis=1))
        sses.append(np.where(inl, r, 0.0).sum(axis=1))
    return np.concatenate(counts), np.concatenate(sses)


def _case(rng: np.random.Generator, n: int):
    from scipy.spatial.transform import Rotation

    src = rng.normal(scale=0.5, size=(n, 3))
    R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    tgt = src @ R.T + rng.normal(scale=0.3, size=3) + rng.normal(scale=0.02, size=src.shape)
    bad = rng.permutation(n)[: int(rng.uniform(0.85, 0.97) * n)]
    tgt[bad] = rng.normal(scale=0.5, size=(len(bad), 3))
    return src, tgt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--points", type=int, default=192)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ransac.json"))
    args = ap.parse_args(argv)

    import torch

    from autosynth.registration import ransac

    torch.set_num_threads(1)
    limit_start = matmul_reference()
    print(describe(limit_start))
    compiled, prefilter = ransac._overlap, ransac._rigid_possible

    def everything(pa, pb, distance):
        return np.ones(len(pa), dtype=bool)

    def unbounded(X, T, d2, need=-1):
        return compiled(X, T, d2)

    forms = {"einsum": (overlap_einsum, everything), "compiled": (unbounded, everything),
             "compiled+filter": (unbounded, prefilter), "compiled+filter+bound": (compiled, prefilter)}
    rng = np.random.default_rng(0)
    cases = [_case(rng, args.points) for _ in range(args.cases)]
    ransac.ransac_rigid(*cases[0], 0.1, 600, np.random.default_rng(0))  # compile the kernel
    times = {k: [] for k in forms}
    same = True
    hyps = []
    try:
        for i, (src, tgt) in enumerate(cases):
            res = {}
            for name in (list(forms) if i % 2 == 0 else list(reversed(forms))):
                ransac._overlap, ransac._rigid_possible = forms[name]
                ts = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    res[name] = ransac.ransac_rigid(src, tgt, 0.1, 20000, np.random.default_rng(i))
                    ts.append(time.perf_counter() - t0)
                times[name].append(float(np.median(ts)))
            a = res["einsum"]
            same &= all(np.array_equal(a.pose, b.pose) and a.inliers == b.inliers and a.hypotheses == b.hypotheses
                        for b in res.values())
            hyps.append(int(a.hypotheses))
    finally:
        ransac._overlap, ransac._rigid_possible = compiled, prefilter
    limit_end = matmul_reference()
    print(describe(limit_end))
    med = {k: float(np.median(v)) for k, v in times.items()}

    def ratio(x, y):
        return [p / q for p, q in zip(times[x], times[y])]

    ratios = {"einsum/compiled": ratio("einsum", "compiled"), "compiled/compiled+filter": ratio("compiled", "compiled+filter"),
              "compiled+filter/compiled+filter+bound": ratio("compiled+filter", "compiled+filter+bound"),
              "compiled/compiled+filter+bound": ratio("compiled", "compiled+filter+bound"),
              "einsum/compiled+filter+bound": ratio("einsum", "compiled+filter+bound")}
    print(f"\n{args.cases} cases, {args.points} correspondences, {min(hyps)}-{max(hyps)} hypotheses drawn\n")
    print("| form | seconds per call (median) |\n|---|---|")
    for k, v in med.items():
        print(f"| {k} | {v:.4f} |")
    print()
    for k, r in ratios.items():
        print(f"ratio {k}: {np.median(r):.2f}x (per case {min(r):.2f}-{max(r):.2f})")
    print(f"identical pose, inliers and hypotheses in every case: {same}")
    out = {"cases": args.cases, "points": args.points, "repeats": args.repeats, "hypotheses": hyps,
           "seconds_per_call": times, "median_seconds": med,
           "ratio_median": {k: float(np.median(r)) for k, r in ratios.items()},
           "ratio_range": {k: [float(min(r)), float(max(r))] for k, r in ratios.items()}, "identical": same,
           "machine_limit": {"start": limit_start, "end": limit_end}}
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
