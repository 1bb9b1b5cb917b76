"""The cost claim: one surrogate trial vs one registration-network trial, same machine.

The paper reports 4056x: a BPNet trial takes 1.875 V100-days, while 1000 surrogate
trials take 0.462 V100-days in all. By the paper's own figures that factor combines a
per-trial speed-up (1.875 days / 15 min = 180x) with running about 22.5 surrogate
trials side by side on one GPU (1000 x 15 min / 0.462 days), each needing 1.42 GB.
This script measures both factors here, each stage in its own process so peak memory
is that stage's alone:

    python experiments/cost.py [--preset quick] [--net bpnet] [--out runs/exp-cost]

Results: experiments/results/cost.json and the "cost" section of docs/results_log.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, machine_line, md_table, save_json, write_section  # noqa: E402

PAPER = {"bpnet_trial_days": 1.875, "surrogate_trial_min": 15.0, "search_days_1000": 0.462,
         "surrogate_gpu_gb": 1.42, "claimed": 4056.43}


def timed(cmd: list[str]) -> tuple[float, float]:
    """(seconds, peak RSS in MB) of a child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd)
    _, status, ru = os.wait4(p.pid, 0)
    secs = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"command failed: {' '.join(cmd)}")
    return secs, ru.ru_maxrss * 1024 / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--net", default="bpnet", choices=["bpnet", "idam"])
    ap.add_argument("--out", default="runs/exp-cost")
    ap.add_argument("--labels", default="4,4,4,4,4,4,4,4,4,4,4", help="policy of both trials")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    m = machine()
    py = [sys.executable, "-m", "autosynth"]
    policy = out / "policy.json"
    from autosynth.policy import Policy

    Policy.from_labels(args.labels).save(policy)

    trial_json = out / "trial.json"
    s_secs, s_rss = timed(py + ["fitness", "--policy", str(policy), "--preset", args.preset, "--seed", "0",
                                "--out", str(trial_json)])
    trial = json.loads(trial_json.read_text())
    run = out / f"{args.net}-run"
    if run.exists():
        import shutil

        shutil.rmtree(run)
    r_secs, r_rss = timed(py + ["train", args.net, "--data", str(policy), "--preset", args.preset, "--seed", "0",
                                "--out", str(run)])
    from autosynth.config import load_preset

    cfg = load_preset(args.preset)
    s_iters = int(cfg["fitness"]["iterations"])
    r_iters = int(cfg["registration"]["train"]["iterations"])
    s_step = float(trial["timings"]["train_s"]) / s_iters
    r_train_s = r_secs
    metrics = run / "metrics.json"
    if metrics.exists():  # training loop time alone (without start-up and validation set-up)
        r_train_s = float(json.loads(metrics.read_text()).get("seconds") or r_secs)
    r_step = r_train_s / r_iters

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        cores = os.cpu_count() or 1
    mem_mb = (m["memory_gib"] or 0) * 2**30 / 1e6
    side_by_side_mem = int(mem_mb // max(s_rss, 1.0)) if mem_mb else None
    side_by_side = min(cores, side_by_side_mem or cores)

    per_trial = r_secs / s_secs
    paper_per_trial = PAPER["bpnet_trial_days"] * 24 * 60 / PAPER["surrogate_trial_min"]
    paper_side = 1000 * PAPER["surrogate_trial_min"] / (PAPER["search_days_1000"] * 24 * 60)
    res = {
        "machine": m, "preset": args.preset, "net": args.net, "policy": args.labels,
        "surrogate": {"seconds": s_secs, "peak_rss_mb": s_rss, "iterations": s_iters, "seconds_per_step": s_step,
                      "fitness": trial["fitness"]},
        "registration": {"seconds": r_secs, "peak_rss_mb": r_rss, "iterations": r_iters, "seconds_per_step": r_step},
        "per_trial_speedup": per_trial, "per_step_ratio": r_step / s_step,
        "side_by_side": side_by_side, "side_by_side_memory_bound": side_by_side_mem,
        "combined_speedup": per_trial * side_by_side,
        "paper": {**PAPER, "per_trial_speedup": paper_per_trial, "side_by_side": paper_side,
                  "combined": paper_per_trial * paper_side},
    }
    save_json("cost", res)
    rows = [
        ["surrogate trial (fitness)", f"{s_secs:.1f}", f"{s_rss:.0f}", s_iters, f"{s_step * 1e3:.1f}"],
        [f"{args.net} training trial", f"{r_secs:.1f}", f"{r_rss:.0f}", r_iters, f"{r_step * 1e3:.1f}"],
    ]
    text = "\n".join([
        "## Cost of a surrogate trial vs a registration-network trial",
        "",
        f"Command: `python experiments/cost.py --preset {args.preset} --net {args.net}`. Machine: {machine_line(m)}.",
        "",
        md_table(["stage", "seconds", "peak RSS (MB)", "iterations", "ms / step"], rows),
        "",
        md_table(["factor", "here", "paper"], [
            ["per-trial speed-up", f"{per_trial:.1f}x", f"{paper_per_trial:.0f}x (1.875 V100-days / 15 min)"],
            ["trials side by side", f"{side_by_side} (CPU-bound: {cores} cores; memory would allow {side_by_side_mem})",
             f"{paper_side:.1f} (1000 x 15 min in 0.462 GPU-days, 1.42 GB each)"],
            ["combined", f"{per_trial * side_by_side:.1f}x", f"{paper_per_trial * paper_side:.0f}x (claimed 4056.43x)"],
        ]),
        "",
        "Both trials here use the preset's budgets, not training to convergence: the quick "
        "preset trains the registration network for minutes where the paper trains BPNet for "
        "days, so the per-trial factor here is far below the paper's. The per-step ratio "
        f"({r_step / s_step:.1f}x) is the architecture's cost ratio at these sizes.",
    ])
    write_section("cost", text)
    print(text)


if __name__ == "__main__":
    main()
