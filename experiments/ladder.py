"""Where is the value lost? Trained networks against their untrained prior, on the same scenes.

The learning issue's diagnostic ladder: the same network, steps and evaluation for

* ``prior``: the network after 2 steps (``features: fpfh_dense`` with its learned gain
  still ~0: dense FPFH + Sinkhorn + RANSAC + ICP),
* ``indomain``: trained on a BOP training split rendered from the *evaluation objects'*
  own meshes exactly as the evaluation scenes are (an upper bound and a diagnostic only,
  never an AutoSynth result),
* ``searched`` (and variants): trained on D_syn of the searched policy,

plus RANSAC(FPFH) as the classical row, all evaluated by `autosynth evaluate` on the
same rendered test scenes. Per row: mean R@10deg and AR with 95% bootstrap intervals over
instances, and the paired difference row minus ``prior`` (instances resampled jointly,
`_common.seeds_bootstrap`). Each ``--run`` may be given several times under one name
(training seeds): its seeds are resampled too.

    python experiments/ladder.py --bop-root BOP --datasets lmo tudl \\
        --run prior=RUNS/a_prior --run indomain=RUNS/b_indomain --run searched=RUNS/c_searched \\
        --out runs/ladder [--max-instances 0] [--key ladder]

Writes the KEY section of docs/results_log.md and experiments/results/KEY.json; the
evaluation reports stay under OUT (an existing report is reused).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, machine_line, md_table, run_cli, save_json, seeds_bootstrap, write_section  # noqa: E402

from autosynth.eval.estimates import method_label  # noqa: E402


def _rows(rep: Path) -> dict[str, dict[tuple, dict]]:
    rows: dict[str, dict[tuple, dict]] = {}
    with open(rep / "instances.csv") as fh:
        for r in csv.DictReader(fh):
            rows.setdefault(r["method"], {})[(r["scene_id"], r["im_id"], r["gt_id"])] = r
    return rows


def _score(r: dict, metric: str) -> float:
    if metric == "AR":
        return float(r["ar"])
    return float(float(r["rot_err_deg"]) < 10.0)  # R@10deg


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop-root", required=True, type=Path)
    ap.add_argument("--datasets", nargs="+", default=["lmo", "tudl"])
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_FOLDER (repeat a name for seeds)")
    ap.add_argument("--reference", default="prior", help="row the paired differences are taken against")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--max-instances", type=int, default=0)
    ap.add_argument("--key", default="ladder", help="docs/results_log.md section and results JSON name")
    ap.add_argument("--command", default=None, help="the command line to quote in the docs (default: this one)")
    ap.add_argument("--title", default="Where the value is lost: trained networks against their untrained prior",
                    help="the section's heading")
    args = ap.parse_args(argv)

    runs: dict[str, list[Path]] = {}
    for item in args.run:
        name, _, path = item.partition("=")
        if not path or not (Path(path) / "metrics.json").is_file():
            raise SystemExit(f"--run {item!r}: expected NAME=RUN_FOLDER of a finished training run")
        runs.setdefault(name, []).append(Path(path))
    if args.reference not in runs:
        raise SystemExit(f"--reference {args.reference!r} is not one of the --run names {sorted(runs)}")
    m = machine()
    t0 = time.perf_counter()
    labels = {str(p): method_label(f"bpnet:{p}") for ps in runs.values() for p in ps}
    res: dict = {"machine": m, "preset": args.preset, "runs": {k: [str(p) for p in v] for k, v in runs.items()},
                 "training": {}, "datasets": {}}
    for name, ps in runs.items():
        res["training"][name] = [{k: json.loads((p / "metrics.json").read_text()).get(k)
                                  for k in ("data", "steps", "seconds", "best")} for p in ps]
    lines = [f"## {args.title}", "",
             f"Measured on {machine_line(m)}. Command:", "", "```",
             args.command or "python experiments/ladder.py " + " ".join(argv if argv is not None else sys.argv[1:]),
             "```", ""]
    for ds in args.datasets:
        rows: dict[str, dict[tuple, dict]] = {}
        methods = [(labels[str(p)], f"bpnet:{p}") for ps in runs.values() for p in ps] + [("ransac", "ransac")]
        for label, method in methods:  # one report per method: a row added later reuses the others
            rep = args.out / f"eval_{ds}_{label}"
            if not (rep / "summary.json").is_file():
                run_cli("evaluate", "--method", method, "--bop-root", str(args.bop_root), "--dataset", ds,
                        "--split", "test", "--out", str(rep), "--preset", args.preset,
                        "--set", f"eval.max_instances={args.max_instances}", log=args.out / f"eval_{ds}_{label}.log")
            rows[label] = _rows(rep)[label]
        keys = sorted(set.intersection(*(set(r) for r in rows.values())))
        out_ds: dict = {"instances": len(keys)}
        for metric in ("R@10deg", "AR"):
            cells = {name: np.stack([[_score(rows[labels[str(p)]][k], metric) for k in keys] for p in ps])
                     for name, ps in runs.items()}
            cells["ransac"] = np.array([[_score(rows["ransac"][k], metric) for k in keys]])
            out_ds[metric] = {"prior_minus": seeds_bootstrap(cells, reference=args.reference)}
            # differences row - reference: flip the sign of reference - row
            diffs = {k: {"mean": -v["mean"], "ci": [-v["ci"][1], -v["ci"][0]], "p_not_better": 1.0 - v["p_not_better"]}
                     for k, v in out_ds[metric]["prior_minus"]["differences"].items()}
            out_ds[metric]["minus_reference"] = diffs
        res["datasets"][ds] = out_ds
        lines += [f"### `{ds}` ({len(keys)} target instances)", ""]
        table = []
        for name in [*runs, "ransac"]:
            row = [name]
            for metric in ("R@10deg", "AR"):
                c = out_ds[metric]["prior_minus"]["cells"][name]
                row.append(f"{c['mean']:.3f} [{c['ci'][0]:.3f}, {c['ci'][1]:.3f}]")
                if name == args.reference:
                    row.append("–")
                else:
                    d = out_ds[metric]["minus_reference"][name]
                    row.append(f"{d['mean']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}]")
            table.append(row)
        lines += [md_table(["row", "R@10deg", f"R@10 minus {args.reference}", "AR", f"AR minus {args.reference}"], table), ""]
    res["seconds"] = time.perf_counter() - t0
    save_json(args.key, res)
    write_section(args.key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
