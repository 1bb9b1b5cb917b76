"""`autosynth train bpnet --preset cpu` with one and with two pair-making workers.

    PYTHONPATH=src python benchmarks/bench_train_workers.py [--steps 240] [--repeats 2] [--data D.h5]

With the `cpu` preset's learned metric (`learned: fpfh_metric`) a training step is a few
milliseconds of network; the step waits for its batch of eight pairs, each rendered with the
sensor model and given the dense FPFH of both clouds in a DataLoader worker
(`registration.train.workers`). This runs the same short training (``--steps`` steps, the
`cpu` preset otherwise as shipped, validation at the first and the last step only) with
``workers=1`` and ``workers=2``, interleaved (1, 2, 2, 1, ...), as separate command-line runs,
and reports:

- the training steps per second between step 10 and the last logged step before the final
  validation, from each run's ``log.csv`` (the steady state, without start-up and validation);
- the whole command's wall time;
- whether the two settings end with the same weights (the pair stream is a pure function of
  the seed and the pair index, so the worker count must not change the run).

The machine's dense matmul rate at the start and the end (`machine_limit`). Without
``--data`` a D_syn is generated first (the ladder's searched policy, 256 shapes of 1024
points, seed 0, as in docs/results_log.md's Table 6 at `cpu`).

Writes ``benchmarks/results/train_workers.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine_limit import describe, matmul_reference  # noqa: E402

LABELS = "4,8,1,4,7,2,3,6,2,1,8"
ENV = {**os.environ, "PYTHONPATH": str(ROOT / "src")}  # the commands run this tree's code


def _cli() -> list[str]:
    return [sys.executable, "-m", "autosynth"]  # with PYTHONPATH=src below: this tree's code


def steady_rate(log: Path, steps: int) -> float:
    """Steps per second between step 10 and the last logged step before ``steps`` (the final
    validation), from a run's ``log.csv``."""
    rows = [(int(r["step"]), float(r["seconds"])) for r in csv.DictReader(log.open()) if r["seconds"] != ""]
    inside = [(s, t) for s, t in rows if 10 <= s < steps]
    if len(inside) < 2:
        raise SystemExit(f"{log}: too few logged steps between 10 and {steps} (use --steps >= 40)")
    (s0, t0), (s1, t1) = inside[0], inside[-1]
    return (s1 - s0) / (t1 - t0)


def run(data: Path, out: Path, workers: int, steps: int, seed: int) -> dict:
    """One training run; its wall time, steady step rate and final weights' file."""
    if out.exists():
        shutil.rmtree(out)
    cmd = _cli() + ["train", "bpnet", "--data", str(data), "--preset", "cpu", "--seed", str(seed), "--out", str(out),
                    "--quiet", "--set", f"registration.train.workers={workers}",
                    "--set", f"registration.train.iterations={steps}", "--set", f"registration.train.val_every={steps}",
                    "--set", f"registration.train.checkpoint_every={steps}"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=ENV)
    wall = time.perf_counter() - t0
    return {"workers": workers, "wall_s": wall, "steps_per_s": steady_rate(out / "log.csv", steps),
            "load_avg": list(os.getloadavg())}


def same_weights(a: Path, b: Path) -> bool:
    import torch

    wa = torch.load(a / "last.pt", map_location="cpu", weights_only=False)["model"]
    wb = torch.load(b / "last.pt", map_location="cpu", weights_only=False)["model"]
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=240)
    ap.add_argument("--repeats", type=int, default=2, help="pairs of runs (order 1,2 then 2,1, ...)")
    ap.add_argument("--data", default=None, help="a D_syn .h5 (default: generated into the work folder)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_train_workers"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_workers.json"))
    args = ap.parse_args(argv)

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    limit_start = matmul_reference()
    print(describe(limit_start))
    data = Path(args.data) if args.data else work / "dsyn.h5"
    if not args.data and not data.is_file():
        subprocess.run(_cli() + ["generate", "--labels", LABELS, "--num-shapes", "256", "--points", "1024", "--seed", "0",
                                 "--preset", "cpu", "--out", str(data)], check=True, env=ENV)
    runs = []
    for r in range(args.repeats):
        for w in ((1, 2) if r % 2 == 0 else (2, 1)):
            rec = run(data, work / f"w{w}_r{r}", w, args.steps, args.seed)
            print(f"workers={w} repeat {r}: {rec['steps_per_s']:.2f} steps/s, wall {rec['wall_s']:.1f} s, "
                  f"load {rec['load_avg'][0]:.1f}")
            runs.append(rec)
    identical = all(same_weights(work / f"w1_r{r}", work / f"w2_r{r}") for r in range(args.repeats))
    limit_end = matmul_reference()
    print(describe(limit_end))

    def pick(w, key):
        return [x[key] for x in runs if x["workers"] == w]

    rate = {w: float(np.median(pick(w, "steps_per_s"))) for w in (1, 2)}
    wall = {w: float(np.median(pick(w, "wall_s"))) for w in (1, 2)}
    ratios = [b / a for a, b in zip(pick(1, "steps_per_s"), pick(2, "steps_per_s"))]
    print(f"\n`train bpnet --preset cpu`, {args.steps} steps, {args.repeats} run(s) per setting, interleaved\n")
    print("| workers | steps/s, steady (median) | wall s (median) |\n|---|---|---|")
    for w in (1, 2):
        print(f"| {w} | {rate[w]:.2f} | {wall[w]:.1f} |")
    print(f"\nsteady rate, 2 workers / 1: {np.median(ratios):.2f}x (per pair of runs {min(ratios):.2f}-{max(ratios):.2f}); "
          f"wall {wall[1] / wall[2]:.2f}x; the same final weights: {identical}")
    out = {"steps": args.steps, "repeats": args.repeats, "seed": args.seed, "labels": LABELS if not args.data else None,
           "runs": runs, "median_steps_per_s": rate, "median_wall_s": wall, "ratio_median": float(np.median(ratios)),
           "ratio_range": [float(min(ratios)), float(max(ratios))], "identical_weights": identical,
           "machine_limit": {"start": limit_start, "end": limit_end}}
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
