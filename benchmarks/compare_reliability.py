"""The same fitness trials under two versions of the code: how far each trial moved, against
the seed-to-seed spread of the fitness.

    python benchmarks/compare_reliability.py OLD.json NEW.json [--estimator tail@500] [--out OUT.json]

OLD and NEW are `bench_reliability.py` reports of the same policies and seeds (the same
command, run on two trees). For the estimator it prints and writes: per trial the difference
NEW - OLD (absolute and relative), their median and largest size, the within-policy
(seed-to-seed) standard deviation of each run, the Spearman rank correlation of the policies'
seed means between the runs (with the seed-to-seed Spearman of each run beside it), and the
largest change of a policy's mean in units of its seed spread.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parents[1]


def _table(report: dict, estimator: str) -> dict[str, np.ndarray]:
    try:
        per = report["fitness"][estimator]
    except KeyError:
        raise SystemExit(f"estimator {estimator!r} not in the report; it has {sorted(report['fitness'])}") from None
    return {p: np.asarray(v, dtype=float) for p, v in per.items()}


def _within_sd(t: dict[str, np.ndarray]) -> float:
    """Pooled within-policy standard deviation (seeds of one policy)."""
    dev = [v - v.mean() for v in t.values() if len(v) > 1]
    dof = sum(len(v) - 1 for v in t.values() if len(v) > 1)
    return float(np.sqrt(sum(float((d ** 2).sum()) for d in dev) / max(1, dof)))


def _seed_spearman(t: dict[str, np.ndarray]) -> float:
    """Mean Spearman between the policies' values of every two seeds."""
    m = np.stack([t[p] for p in sorted(t)])
    rs = [spearmanr(m[:, i], m[:, j])[0] for i in range(m.shape[1]) for j in range(i + 1, m.shape[1])]
    return float(np.mean(rs)) if rs else float("nan")


def compare(old: dict, new: dict, estimator: str) -> dict:
    a, b = _table(old, estimator), _table(new, estimator)
    if sorted(a) != sorted(b) or any(len(a[p]) != len(b[p]) for p in a):
        raise SystemExit("the two reports do not hold the same policies and seeds")
    pols = sorted(a)
    diff = np.concatenate([b[p] - a[p] for p in pols])
    rel = np.concatenate([(b[p] - a[p]) / a[p] for p in pols])
    sd_a, sd_b = _within_sd(a), _within_sd(b)
    mean_a = np.array([a[p].mean() for p in pols])
    mean_b = np.array([b[p].mean() for p in pols])
    n_seeds = len(a[pols[0]])
    shift_in_se = np.abs(mean_b - mean_a) / (sd_a / np.sqrt(n_seeds))
    return {
        "estimator": estimator, "policies": len(pols), "seeds": n_seeds,
        "diff": {p: (b[p] - a[p]).tolist() for p in pols},
        "abs_diff_median": float(np.median(np.abs(diff))), "abs_diff_max": float(np.abs(diff).max()),
        "rel_diff_median": float(np.median(np.abs(rel))), "rel_diff_max": float(np.abs(rel).max()),
        "mean_diff": float(diff.mean()),
        "within_policy_sd_old": sd_a, "within_policy_sd_new": sd_b,
        "abs_diff_median_over_within_sd": float(np.median(np.abs(diff)) / sd_a),
        "spearman_policy_means_old_new": float(spearmanr(mean_a, mean_b)[0]),
        "seed_to_seed_spearman_old": _seed_spearman(a), "seed_to_seed_spearman_new": _seed_spearman(b),
        "largest_policy_mean_shift_in_seed_se": float(shift_in_se.max()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--estimator", default="tail@500")
    ap.add_argument("--out", default=None, help="JSON to write (default: print only)")
    args = ap.parse_args(argv)
    old, new = (json.loads(Path(f).read_text()) for f in (args.old, args.new))
    r = compare(old, new, args.estimator)
    print(f"{r['policies']} policies x {r['seeds']} seeds, {r['estimator']}")
    print(f"  |new - old| per trial: median {r['abs_diff_median']:.4f} ({100 * r['rel_diff_median']:.2f}%), "
          f"max {r['abs_diff_max']:.4f} ({100 * r['rel_diff_max']:.2f}%), mean new - old {r['mean_diff']:+.4f}")
    print(f"  seed-to-seed sd within a policy: old {r['within_policy_sd_old']:.4f}, new {r['within_policy_sd_new']:.4f}"
          f" (median change = {r['abs_diff_median_over_within_sd']:.2f} of it)")
    print(f"  Spearman of the policy means, old vs new: {r['spearman_policy_means_old_new']:.3f}; seed to seed: "
          f"old {r['seed_to_seed_spearman_old']:.3f}, new {r['seed_to_seed_spearman_new']:.3f}")
    print(f"  largest change of a policy mean: {r['largest_policy_mean_shift_in_seed_se']:.2f} standard errors "
          f"of its {r['seeds']}-seed mean")
    if args.out:
        sys.path.insert(0, str(ROOT / "src"))
        from autosynth.io import provenance, write_json

        r["inputs"] = [Path(args.old).name, Path(args.new).name]
        # the machines the two runs measured (each report's own matmul reference)
        r["machine_limit_old"], r["machine_limit"] = old.get("machine_limit"), new.get("machine_limit")
        r["provenance"] = provenance(kind="benchmark", name="compare_reliability")
        write_json(args.out, r)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
