"""Paper Table 5 analogue: which target dataset D_tgt should guide the search?

Two searches with the same budget and seed: one with the real scanned object (the
Stanford bunny, the paper's "AS(Real)"), one with the designed mesh set as target (the
curated meshes standing in for MN40(01), the paper's "AS(MN40(01))"). BPNet is then
trained on each searched policy's D_syn, and on the designed set itself ("MN40(01)"),
with the same budget, and all are evaluated on the same rendered BOP scenes.

    python experiments/table5_target.py [--preset quick] [--out runs/exp-table5]

Results: experiments/results/table5.json and the "table5" section of docs/results_log.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, machine_line, md_table, run_cli, save_json, write_section  # noqa: E402

COLS = ["R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d", "AR"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--net", default="bpnet", choices=["bpnet", "idam"])
    ap.add_argument("--out", default="runs/exp-table5")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from autosynth.config import load_preset
    from autosynth.paths import resolve_data_path

    cfg = load_preset(args.preset)
    m = machine()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bunny = str(resolve_data_path(cfg["target"]["path"]))
    designed = str(resolve_data_path(cfg["pipeline"]["designed"]))
    common = ["--preset", args.preset, "--seed", str(args.seed)]
    rows = []
    models = {}
    for name, target in (("AS(Real: bunny)", bunny), ("AS(designed set)", designed)):
        tag = "real" if "Real" in name else "designed"
        run = out / f"search-{tag}"
        if not (run / "best_policy.json").exists():
            run_cli("search", "--target", target, "--out", str(run), "--resume", *common)
        best = json.loads((run / "best_policy.json").read_text())
        pol = out / f"policy-{tag}.json"
        pol.write_text(json.dumps(best["policy"]))
        models[name] = (out / f"{args.net}-{tag}", str(pol), best)
    models["designed set itself"] = (out / f"{args.net}-designed-set", designed, None)
    import shutil

    for mdir, data, _ in models.values():
        if (mdir / "best.pt").exists():
            continue
        resume = (mdir / "last.pt").exists()
        if mdir.exists() and not resume:
            shutil.rmtree(mdir)
        run_cli("train", args.net, "--data", data, "--out", str(mdir), "--preset", args.preset,
                "--seed", str(args.seed), *(["--resume"] if resume else []))
    bop = out / "bop"
    if not bop.exists():
        for ds, models_dir in cfg["pipeline"]["render"].items():
            run_cli("render-bop", "--out", str(bop), "--models", str(resolve_data_path(models_dir)), "--dataset", ds,
                    "--preset", args.preset, "--seed", str(args.seed))
    evals = {}
    for ds in cfg["pipeline"]["render"]:
        rep = out / "eval" / ds
        cmd = ["evaluate", "--bop-root", str(bop), "--dataset", ds, "--split", "test", "--out", str(rep),
               "--preset", args.preset]
        for mdir, _, _ in models.values():
            cmd += ["--method", f"{args.net}:{mdir}"]
        run_cli(*cmd)
        evals[ds] = json.loads((rep / "summary.json").read_text())
    for name, (mdir, _, best) in models.items():
        spec = f"{args.net}:{mdir}"
        n = sum(int(evals[ds][spec]["n"]) for ds in evals)
        vals = [sum(float(evals[ds][spec][c]) * int(evals[ds][spec]["n"]) for ds in evals) / max(n, 1) for c in COLS]
        rows.append([name, n] + vals + [None if best is None else best["fitness"]])
    secs = time.perf_counter() - t0
    res = {"machine": m, "preset": args.preset, "net": args.net, "rows": rows, "seconds": secs}
    save_json("table5", res)
    text = "\n".join([
        "## Table 5 analogue: the target dataset of the search",
        "",
        f"Command: `python experiments/table5_target.py --preset {args.preset} --net {args.net}` "
        f"({secs / 60:.0f} min). Machine: {machine_line(m)}. Accuracy over the rendered LM-O and "
        "TUD-L scenes (instance-weighted); fitness = the search's best surrogate Chamfer on its own target.",
        "",
        md_table(["training data", "n"] + COLS + ["search fitness"], rows),
    ])
    write_section("table5", text)
    print(text)


if __name__ == "__main__":
    main()
