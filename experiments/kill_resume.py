"""Kill -9 the pipeline at random moments, resume it to the end, compare with a clean run.

    python experiments/kill_resume.py [--preset quick] [--out runs/killtest] [--kills 3]
        [--min-s 30] [--max-s 150] [--seed 20261216] [--reference runs/demo]

Each round starts ``autosynth pipeline --preset P --out OUT --resume`` in its own process
group and sends SIGKILL to the whole group after a seeded random delay; a last run
resumes to completion. With ``--reference`` (an uninterrupted run of the same preset and
seed, e.g. ``make demo``'s runs/demo), it then checks that nothing was lost or changed:
the best policy, every journaled trial's seed, parent, policy and fitness (by trial id:
line order and timings may differ), and every AR of every evaluated method. With several search workers the tournaments depend on completion order,
so only the trial seeds and the journal's own consistency must match then, and the
networks' AR only when the best policy came out the same. Exit status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path


def _journal(run: Path) -> dict:
    lines = (run / "search" / "journal.jsonl").read_text().splitlines()
    return {r["trial"]: r for r in map(json.loads, lines)}


def _workers(run: Path) -> int:
    import yaml

    return int(yaml.safe_load((run / "search" / "config.yaml").read_text())["search"]["workers"])


def _ars(run: Path) -> dict:
    out = {}
    for f in sorted((run / "eval").glob("*/summary.json")):
        for key, row in json.loads(f.read_text()).items():
            if isinstance(row, dict) and "AR" in row:
                out[(f.parent.name, key.replace(str(run), "RUN"))] = row["AR"]
    return out


def compare(ref: Path, out: Path) -> int:
    """Print the checks of a resumed run ``out`` against the uninterrupted ``ref``; 0 if all pass."""
    ja, jb = _journal(ref), _journal(out)
    best_a = json.loads((ref / "best_policy.json").read_text())
    best_b = json.loads((out / "best_policy.json").read_text())
    ok_b = [r for r in jb.values() if r["status"] == "ok"]
    checks = {
        # always: every trial once, each with the seed derived from (run seed, trial)
        "journal: the same trials, each with the same seed": {t: r["seed"] for t, r in ja.items()}
        == {t: r["seed"] for t, r in jb.items()},
        "best_policy.json is the journal's best trial": best_b["policy"]
        == min(ok_b, key=lambda r: r["fitness"])["policy"],
    }
    same_choices = all(ja[t][f] == jb[t][f] for t in ja if t in jb for f in ("parent", "policy", "fitness"))
    workers = _workers(out)
    if workers == 1:  # serial: the resumed run must make exactly the same choices
        checks["journal: same parents, policies and fitnesses"] = same_choices
        checks["best policy"] = best_a["policy"] == best_b["policy"]
    else:
        print(f"  info {workers} workers: tournaments depend on completion order (README, 'Parallel runs are "
              f"asynchronous'); same choices as the reference: {same_choices}; same best policy: "
              f"{best_a['policy'] == best_b['policy']}")
    a, b = _ars(ref), _ars(out)
    checks["same evaluated methods"] = sorted(a) == sorted(b)
    for k in sorted(set(a) & set(b)):
        learned = ":" in k[1]  # networks trained on the searched policy's data
        if learned and best_a["policy"] != best_b["policy"]:
            continue
        checks[f"AR {k[0]} {k[1]}"] = a[k] == b[k]
    for name, ok in checks.items():
        print(f"  {'ok  ' if ok else 'DIFF'} {name}")
    return 0 if all(checks.values()) else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--out", default="runs/killtest")
    ap.add_argument("--kills", type=int, default=3)
    ap.add_argument("--min-s", type=float, default=30.0)
    ap.add_argument("--max-s", type=float, default=150.0)
    ap.add_argument("--seed", type=int, default=20261216)
    ap.add_argument("--reference", default=None, help="an uninterrupted run folder to compare with")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "autosynth", "pipeline", "--preset", args.preset, "--out", str(out), "--resume"]
    rng = random.Random(args.seed)
    for i in range(args.kills):
        delay = rng.uniform(args.min_s, args.max_s)
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            p.wait(timeout=delay)
            print(f"round {i + 1}: finished before its kill at {delay:.0f} s")
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            stages = sorted(s.stem for s in (out / "stages").glob("*.json")) if (out / "stages").exists() else []
            print(f"round {i + 1}: kill -9 at {delay:.0f} s; stages done so far: {', '.join(stages) or 'none'}")
    t0 = time.perf_counter()
    rc = subprocess.call(cmd)
    print(f"final resume: exit {rc} in {time.perf_counter() - t0:.0f} s")
    if rc != 0 or not (out / "report.md").exists():
        return 1
    if not args.reference:
        return 0
    return compare(Path(args.reference), out)


if __name__ == "__main__":
    sys.exit(main())
