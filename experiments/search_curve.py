"""The curve of one search: best and typical fitness as trials go on, and the seconds per trial.

Reads the journal of a finished `autosynth search` run folder and writes, per trial, its
kind, labels, fitness, seconds and the best fitness so far; per window of ``--window``
trials the mean and median fitness and the best so far at its end; the distinct policies
tried; and the seconds per trial (median, range, wall time of the whole run).

    python experiments/search_curve.py RUN_FOLDER [--window 20] [--key search_curve]

Writes the KEY section of docs/results_log.md and experiments/results/KEY.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from datetime import datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, save_json, write_section  # noqa: E402


def read_journal(run: Path) -> list[dict]:
    """The finished trials (status ok) of ``run``'s journal, in journal order."""
    path = run / "journal.jsonl"
    if not path.is_file():
        raise SystemExit(f"{run}: no journal.jsonl (not a search run folder)")
    trials = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [t for t in trials if t.get("status") == "ok" and t.get("fitness") is not None]


def curve(trials: list[dict], window: int) -> dict:
    """The per-trial rows, the windows and the totals of a search (see the module doc)."""
    if not trials:
        raise SystemExit("the journal holds no finished trial")
    best, rows = float("inf"), []
    for i, t in enumerate(trials, 1):
        best = min(best, float(t["fitness"]))
        rows.append({"n": i, "trial": t["trial"], "kind": t["kind"], "labels": ",".join(map(str, t["labels"])),
                     "fitness": float(t["fitness"]), "best": best, "seconds": float(t["seconds"])})
    windows = []
    for a in range(0, len(rows), window):
        w = rows[a:a + window]
        windows.append({"trials": f"{w[0]['n']}-{w[-1]['n']}", "mean": statistics.fmean(r["fitness"] for r in w),
                        "median": statistics.median(r["fitness"] for r in w), "best_so_far": w[-1]["best"]})
    secs = [r["seconds"] for r in rows]
    start = datetime.fromisoformat(trials[0]["started"])
    end = datetime.fromisoformat(trials[-1]["finished"])
    top = min(rows, key=lambda r: r["fitness"])
    return {"trials": rows, "windows": windows, "distinct_policies": len({r["labels"] for r in rows}),
            "best": {"n": top["n"], "labels": top["labels"], "fitness": top["fitness"]},
            "seconds_per_trial": {"median": statistics.median(secs), "min": min(secs), "max": max(secs)},
            "wall_seconds": (end - start).total_seconds()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a search run folder")
    ap.add_argument("--window", type=int, default=20)
    ap.add_argument("--key", default="search_curve")
    args = ap.parse_args(argv)
    res = curve(read_journal(args.run), args.window)
    meta = json.loads((args.run / "run.json").read_text()) if (args.run / "run.json").is_file() else {}
    res["run"] = {k: meta.get(k) for k in ("code_version", "strategy", "trials", "seed", "workers")}
    s = res["seconds_per_trial"]
    cmd = "python experiments/search_curve.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"## One search of {len(res['trials'])} trials: the curve", "", "```", cmd, "```", "",
             f"{res['distinct_policies']} distinct policies; best {res['best']['fitness']:.3f} "
             f"({res['best']['labels']}, trial {res['best']['n']}); seconds per trial median {s['median']:.1f} "
             f"(range {s['min']:.1f}-{s['max']:.1f}); wall {res['wall_seconds'] / 60:.1f} min.", "",
             md_table(["trials", "mean fitness", "median", "best so far"],
                      [[w["trials"], w["mean"], w["median"], w["best_so_far"]] for w in res["windows"]])]
    save_json(args.key, res)
    write_section(args.key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
