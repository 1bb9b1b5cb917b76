"""Paper Table 7 analogue: pre-train on the searched data, fine-tune on real training scenes.

On the TUD-L object models (``data:bop_tudl/models``, dataset ``tudl``) a training split
and a test split are rendered with different seeds (and, as every non-test split, the
training split draws its scenes from its own ``(seed, split)`` stream, so the two never
share an arrangement or a viewpoint). Then one network (default BPNet) with the same
step budget per stage (``registration.train.iterations`` of the preset) is

  (a) trained on the training split only          (``train NET --data bop:.../train``),
  (b) trained on the searched data only           (``train NET --data POLICY.json``),
  (c) (b)'s best.pt fine-tuned on the training split (``train NET --data bop:... --init (b)``),

and all three are evaluated on the test split with ``autosynth evaluate`` (the Table 6
metrics). The searched policy is ``best_policy`` of experiments/results/table6.json
unless ``--policy FILE`` is given.

    python experiments/table7_finetune.py [--preset quick] [--net bpnet|idam] [--out runs/exp-table7]

Every stage is cached in the run folder (rendered splits, finished training runs, the
evaluation report): a rerun only redoes what is missing. Results go to
experiments/results/table7.json and the "table7" section of docs/results_log.md.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

from autosynth.registration.learned.describe import describe_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine, machine_line, md_table, run_cli, save_json, summary_of, write_section  # noqa: E402

COLS = ["R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR"]
STAGES = [("real", "trained on the real training split only"),
          ("searched", "trained on the searched data only (AutoSynth)"),
          ("finetuned", "searched pre-training, fine-tuned on the real training split")]
#: the paper's Table 7 (BPNet, TUD-L test): R@5, R@10, R@20, t@1cm, t@2cm, t@5cm, ADD@0.1d
PAPER = {"real": [0.91, 0.92, 0.93, 0.86, 0.95, 0.99, 0.93],
         "searched": [0.78, 0.81, 0.85, 0.77, 0.86, 0.95, 0.84],
         "finetuned": [0.94, 0.95, 0.96, 0.90, 0.97, 1.00, 0.96]}


RAN: list[str] = []  # stages this invocation ran (the others came from the cache)


def _timed(out: Path, name: str, fn) -> None:
    """Run ``fn()`` and record its wall seconds in ``out/stage_seconds.json`` (kept across reruns)."""
    from autosynth.io import write_json

    RAN.append(name)
    f = out / "stage_seconds.json"
    t0 = time.perf_counter()
    fn()
    d = json.loads(f.read_text()) if f.is_file() else {}
    d[name] = time.perf_counter() - t0
    write_json(f, d)


def _render(out: Path, models: str, split: str, scenes: int, images: int, seed: int, preset: str) -> None:
    if (out / "bop" / "tudl" / split).is_dir():
        print(f"cached: {out / 'bop' / 'tudl' / split}", flush=True)
        return
    _timed(out, f"render-{split}", lambda: run_cli("render-bop", "--models", models, "--dataset", "tudl", "--out", str(out / "bop"), "--split", split,
            "--scenes", str(scenes), "--images-per-scene", str(images), "--seed", str(seed), "--preset", preset))


def _train(net: str, data: str, run: Path, preset: str, iterations: int, init: Path | None = None,
           sets: tuple[str, ...] = ()) -> dict:
    m = run / "metrics.json"
    if m.is_file() and json.loads(m.read_text()).get("steps") == iterations:
        print(f"cached: {run}", flush=True)
        return json.loads(m.read_text())
    args = ["train", net, "--data", data, "--out", str(run), "--preset", preset]
    for kv in sets:
        args += ["--set", kv]
    if (run / "last.pt").is_file():
        args.append("--resume")  # an interrupted stage continues (a fine-tuning run keeps its init record)
    elif init is not None:
        args += ["--init", str(init)]
    _timed(run.parent.parent, f"train-{run.name}", lambda: run_cli(*args))
    return json.loads(m.read_text())


def _policy_file(args, out: Path) -> tuple[Path, str]:
    if args.policy:
        return Path(args.policy), f"`{args.policy}` (--policy)"
    t6 = RESULTS_DIR / "table6.json"
    if not t6.is_file():
        raise SystemExit(f"{t6} not found: run experiments/table6_feedback.py first or pass --policy FILE")
    best = json.loads(t6.read_text())["best_policy"]
    from autosynth.io import write_json

    p = out / "searched_policy.json"
    write_json(p, best)
    return p, (f"`best_policy` of experiments/results/table6.json (the Table 6 search; fitness "
               f"{best['fitness']:.3f}), copied to `{p}`")


def _instance_stats(rep: Path, specs: dict[str, str]) -> dict:
    """Per-instance rotation errors of each stage (instances.csv): median, and paired comparisons
    of the fine-tuned network with the two others (share of instances where it is better, and a
    seeded bootstrap 95% interval of the difference in median rotation error)."""
    import csv

    import numpy as np

    from autosynth import seeding
    from autosynth.eval.estimates import method_label

    err: dict[str, dict[tuple, float]] = {k: {} for k in specs}
    labels = {method_label(v): k for k, v in specs.items()}
    with open(rep / "instances.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            k = labels.get(r["Method"] if "Method" in r else r["method"])
            if k is not None:
                err[k][(r["scene_id"], r["im_id"], r["gt_id"])] = float(r["rot_err_deg"] or 180.0)
    keys = sorted(set.intersection(*(set(v) for v in err.values())))
    E = {k: np.array([err[k][i] for i in keys]) for k in specs}
    out = {"n": len(keys), "rot_median_deg": {k: float(np.median(E[k])) for k in specs}, "paired": {}}
    rng = seeding.rng(0, "table7", "bootstrap")
    idx = rng.integers(0, len(keys), size=(2000, len(keys)))
    for other in [k for k in specs if k != "finetuned"]:
        d = np.median(E["finetuned"][idx], axis=1) - np.median(E[other][idx], axis=1)
        out["paired"][other] = {"finetuned_better_fraction": float(np.mean(E["finetuned"] < E[other])),
                                "median_diff_deg": float(np.median(E["finetuned"]) - np.median(E[other])),
                                "median_diff_ci95_deg": [float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))]}
    return out


def _reading(ev: dict, st: dict) -> str:
    def order(metric: str) -> str:
        vals = sorted({round(ev[k][metric], 6) for k in ev}, reverse=True)
        groups = [" = ".join(k for k in ev if round(ev[k][metric], 6) == v) + f" {v:.3f}" for v in vals]
        return " > ".join(groups)

    ft = ev["finetuned"]
    wins = {c: all(ft[c] > ev[o][c] for o in ev if o != "finetuned") for c in ("AR", "R@10deg", "ADD@0.1d")}
    lines = [f"Ordering by AR: {order('AR')}; by R@10deg: {order('R@10deg')}; by ADD@0.1d: {order('ADD@0.1d')}."]
    if all(wins.values()):
        lines.append("This matches the paper's ordering (fine-tuned above " + " and ".join(
            o for o in ev if o != "finetuned") + ") on AR, R@10deg and ADD.")
    else:
        lost = [c for c, w in wins.items() if not w]
        lines.append(f"This does not match the paper's ordering (fine-tuned > real-only, searched) on "
                     f"{', '.join(lost)}" + (f"; it does on {', '.join(c for c, w in wins.items() if w)}"
                                            if any(wins.values()) else "") + ".")
    med = st["rot_median_deg"]
    lines.append("Median rotation error over the " + str(st["n"]) + " test instances: "
                 + ", ".join(f"{k} {v:.0f} deg" for k, v in med.items())
                 + " (a uniformly random rotation has a median error of 132 deg).")
    for other, d in st["paired"].items():
        lo, hi = d["median_diff_ci95_deg"]
        lines.append(f"Fine-tuned vs {other}: lower rotation error on {d['finetuned_better_fraction']:.0%} of the "
                     f"instances; median difference {d['median_diff_deg']:+.0f} deg (95% paired bootstrap "
                     f"interval {lo:+.0f} to {hi:+.0f})."
                     + (" The interval contains 0: no measurable difference." if lo <= 0 <= hi else ""))
    return " ".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--net", default="bpnet", choices=["bpnet", "idam"])
    ap.add_argument("--out", default="runs/exp-table7")
    ap.add_argument("--policy", default=None, help="searched POLICY.json (default: table6.json best_policy)")
    ap.add_argument("--models", default="data:bop_tudl/models")
    ap.add_argument("--train-scenes", type=int, default=40)
    ap.add_argument("--test-scenes", type=int, default=4)
    ap.add_argument("--images-per-scene", type=int, default=8)
    ap.add_argument("--train-seed", type=int, default=7001)
    ap.add_argument("--test-seed", type=int, default=7002)
    ap.add_argument("--control", action="store_true",
                    help="also train real-only for twice the budget (the fine-tuned run's total steps): the "
                    "real-only run continued with --resume, which is bit-identical to an uninterrupted run")
    ap.add_argument("--iterations", type=int, default=None,
                    help="training steps per stage (default: the preset's registration.train.iterations); a "
                    "non-default budget writes table7_itN.json and the table7-itN section instead")
    args = ap.parse_args()
    if args.train_seed == args.test_seed:
        raise SystemExit("--train-seed and --test-seed must differ (train and test scenes must not overlap)")
    from autosynth.config import load_preset
    from autosynth.paths import resolve_data_path

    cfg = load_preset(args.preset)
    iterations = int(cfg["registration"]["train"]["iterations"])
    key, sets = "table7", ()
    if args.iterations is not None and args.iterations != iterations:
        iterations = int(args.iterations)
        key, sets = f"table7-it{iterations}", (f"registration.train.iterations={iterations}",)
    m = machine()
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    models = str(resolve_data_path(args.models))
    policy, policy_note = _policy_file(args, out)
    print(f"searched policy: {policy_note}", flush=True)

    _render(out, models, "test", args.test_scenes, args.images_per_scene, args.test_seed, args.preset)
    _render(out, models, "train", args.train_scenes, args.images_per_scene, args.train_seed, args.preset)
    bop_train = f"bop:{out / 'bop' / 'tudl' / 'train'}"
    stages = list(STAGES)
    if args.control:
        stages.append(("real2x", f"trained on the real training split only, {2 * iterations} steps (control: "
                                 "the fine-tuned run's total)"))
    runs = {k: out / "models" / f"{args.net}-{k}" for k, _ in stages}
    train = {
        "real": _train(args.net, bop_train, runs["real"], args.preset, iterations, sets=sets),
        "searched": _train(args.net, str(policy), runs["searched"], args.preset, iterations, sets=sets),
    }
    train["finetuned"] = _train(args.net, bop_train, runs["finetuned"], args.preset, iterations,
                                init=runs["searched"], sets=sets)
    if args.control:
        if not runs["real2x"].exists():
            shutil.copytree(runs["real"], runs["real2x"])  # then --resume: steps N+1 .. 2N
        train["real2x"] = _train(args.net, bop_train, runs["real2x"], args.preset, 2 * iterations,
                                 sets=(f"registration.train.iterations={2 * iterations}",))

    specs = {k: f"{args.net}:{runs[k]}" for k, _ in stages}
    rep = out / "eval"
    summary = summary_of(rep) if (rep / "summary.json").is_file() else {}
    if not all(s in summary for s in specs.values()) or "icp" not in summary:
        shutil.rmtree(rep, ignore_errors=True)
        cmd = ["evaluate", "--bop-root", str(out / "bop"), "--dataset", "tudl", "--split", "test", "--out", str(rep),
               "--max-instances", "0", "--preset", args.preset, "--no-progress"]
        for s in list(specs.values()) + ["icp"]:
            cmd += ["--method", s]
        _timed(out, "evaluate", lambda: run_cli(*cmd))
        summary = summary_of(rep)
    secs = time.perf_counter() - t0
    stage_s = json.loads((out / "stage_seconds.json").read_text())
    old = RESULTS_DIR / f"{key.replace('-', '_')}.json"
    if not RAN and old.is_file():  # everything cached: report the machine the stages were measured on
        prev = json.loads(old.read_text())
        if prev.get("out", str(out)) == str(out) and prev.get("stage_seconds") == stage_s:
            m = prev["machine"]
    total = sum(stage_s.values())
    ev = {k: summary[specs[k]] for k, _ in stages}
    splits = {}
    for split in ("train", "test"):
        prov = json.loads((out / "bop" / "tudl" / split / "autosynth_provenance.json").read_text())
        splits[split] = {k: prov[k] for k in ("seed", "num_scenes", "images_per_scene", "obj_ids")}
    fin = train["finetuned"]
    splits["train"]["instances_used"] = fin.get("train_instances", 0) + fin.get("val_instances", 0)
    splits["test"]["instances_scored"] = ev["real"]["n"]
    stats = _instance_stats(rep, specs)
    reading = _reading(ev, stats)
    command = "taskset -c 1 python experiments/table7_finetune.py " + " ".join(
        shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "taskset -c 1 python experiments/table7_finetune.py"
    res = {"machine": m, "preset": args.preset, "net": args.net, "seconds": total, "seconds_this_invocation": secs,
           "stage_seconds": stage_s, "command": command, "out": str(out),
           "iterations_per_stage": iterations, "policy_file": str(policy), "policy_source": policy_note,
           "policy": json.loads(Path(policy).read_text()), "splits": splits,
           "train": {k: {x: train[k].get(x) for x in ("steps", "seconds", "best", "untrained",
                                                     "train_instances", "val_instances", "train_shapes", "init")}
                     for k, _ in stages},
           "eval": {k: {c: ev[k][c] for c in ["n"] + COLS} for k, _ in stages},
           "icp": {c: summary["icp"][c] for c in ["n"] + COLS}, "instance_stats": stats, "paper": PAPER,
           "reading": reading}
    label = describe_run(runs["searched"])["name"]  # the network the runs hold (BPNet, FPFH-metric, ...)
    rows = [[f"{label} / {name}", ev[k]["n"]] + [ev[k][c] for c in COLS] for k, name in stages]
    rows.append(["icp (reference, no training)", summary["icp"]["n"]] + [summary["icp"][c] for c in COLS])
    prow = [[f"paper: {k}"] + v for k, v in PAPER.items()]
    lines = [
        "## Table 7 analogue: pre-training on the searched data, fine-tuning on real training scenes"
        + (f" ({iterations} steps per stage)" if sets else ""),
        "",
        f"Command: `{command}` ({total / 60:.1f} min wall on one core, the sum of its stages: "
        + ", ".join(f"{k} {v / 60:.1f}" for k, v in stage_s.items()) + " min). "
        f"Machine: {machine_line(m)}.",
        f"Searched policy: {policy_note}: `{res['policy'].get('policy', res['policy'])}`.",
        f"Data: TUD-L object models (`{args.models}`, objects {splits['test']['obj_ids']}); training split "
        f"`train` {splits['train']['num_scenes']} scenes x {splits['train']['images_per_scene']} images, seed "
        f"{splits['train']['seed']} ({splits['train']['instances_used']} instances used, 10% of the images held out "
        f"for validation); test split `test` {splits['test']['num_scenes']} x {splits['test']['images_per_scene']}, "
        f"seed {splits['test']['seed']} ({splits['test']['instances_scored']} instances scored). Disjoint: "
        "different seeds, and the train split draws from its own (seed, split) stream.",
        f"Budget: {iterations} steps per stage ({args.preset} preset"
        + (", as Tables 4-6" if not sets else f" with --set registration.train.iterations={iterations}")
        + f"); (c) = (b)'s best.pt + "
        f"{iterations} fine-tuning steps with a fresh optimizer.",
        "",
        f"### `tudl` test split ({label})",
        "",
        md_table(["training", "n"] + COLS, rows),
        "",
        "Paper (BPNet, real TUD-L, full budget), for the ordering only:",
        "",
        md_table(["", "R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d"], prow),
        "",
        f"Reading: {reading}",
    ]
    notes = RESULTS_DIR / f"{key.replace('-', '_')}_notes.md"
    if notes.is_file():  # the hand-written interpretation of the measured numbers
        lines += ["", notes.read_text().strip()]
    save_json(key.replace("-", "_"), res)
    write_section(key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
