"""Speed of the surrogate and its kernels, each next to its naive form in the same run.

Default run (about 1-2 minutes on two busy CPU cores):

* dense ``torch.mm`` GFLOP/s (the machine's reference speed, same run);
* Chamfer forward+backward at batch 8, 1024 points: ours (kd-tree search and matmul
  search) against ``torch.cdist`` + min and against the broadcast reference, with the
  largest value and gradient differences;
* kNN (3-D and 64-D features) against the broadcast + argsort reference and against the
  public DGCNN code's form (full matmul + sorted ``topk``);
* one EdgeConv layer forward+backward against the public DGCNN form (concatenated edge
  features through a 1x1 Conv2d);
* a full surrogate training step (forward, Chamfer, backward, Adam) at batch 8 for 512
  and 1024 points, at the same architecture and weights, in three forms: ours; the
  straightforward autoencoder of the public code ("public": concatenated edge features
  through 1x1 convolutions, kNN by full matmul + sorted topk in every layer,
  ``torch.cdist`` + min Chamfer), the baseline the speed-up (``speedup``) is stated
  against; and the public layers with our kNN and Chamfer ("naive layers",
  ``speedup_vs_naive_layers``), which isolates the layer rewrite. Iterations/s, ratios,
  output differences, and achieved GFLOP/s (FLOPs counted by
  ``torch.utils.flop_counter``) next to the dense matmul GFLOP/s;
* peak RSS, and the seconds of one quick-preset trial (``--no-trial`` skips it).

``--rank`` instead measures whether the fitness tells policies apart: the fitness of
6 policies x 3 seeds on the bunny (quick preset) and the Spearman rank correlation of
the policy ranking between every pair of seeds (about 10-20 minutes on two cores).

    python benchmarks/bench_surrogate.py [--threads 1] [--arch quick|paper] [--repeat 5]
    python benchmarks/bench_surrogate.py --rank [--preset quick] [--seeds 0,1,2] [--set key=value ...]

Writes benchmarks/results/bench_surrogate.json (or bench_fitness_rank.json with --rank).
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from autosynth.config import load_preset
from autosynth.device import peak_rss_mb
from autosynth.fitness import run_trial
from autosynth.io import provenance, relative_paths, write_json
from autosynth.nn.chamfer import chamfer, chamfer_cdist, chamfer_naive
from autosynth.nn.dgcnn import EdgeConv
from autosynth.nn.flat_adam import FlatAdam
from autosynth.nn.knn import knn, knn_naive, knn_public
from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters

RESULTS = Path(__file__).resolve().parent / "results"

RANK_POLICIES = {
    # name: labels (rotation, translation, scale, shear xyz, stretch xyz, num_primitives, truncation)
    "zero": "0,0,0,0,0,0,0,0,0,0,0",
    "full-range": "8,8,8,8,8,8,8,8,8,8,8",
    "mild": "2,1,1,1,1,1,2,2,2,1,1",
    "many-parts": "4,4,2,2,2,2,3,3,3,8,2",
    "stretched": "8,0,0,0,0,0,8,8,8,0,0",
    "sheared-cut": "4,2,4,8,8,8,2,2,2,2,8",
}


def timeit(fn, repeat: int, warmup: int = 1) -> float:
    """Median seconds of ``fn()`` over ``repeat`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def bench_matmul(repeat: int) -> float:
    a = torch.randn(1024, 1024, generator=torch.Generator().manual_seed(0))
    b = torch.randn(1024, 1024, generator=torch.Generator().manual_seed(1))
    s = timeit(lambda: torch.mm(a, b), repeat)
    return 2 * 1024 ** 3 / s / 1e9


def bench_chamfer(repeat: int) -> dict:
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(8, 1024, 3, generator=g) * 2 - 1
    y0 = torch.rand(8, 1024, 3, generator=g) * 2 - 1

    def run(f):
        x = x0.clone().requires_grad_()
        y = y0.clone().requires_grad_()
        v = f(x, y)
        v.sum().backward()
        return v.detach(), x.grad, y.grad

    forms = {
        "ours (kd-tree)": lambda x, y: chamfer(x, y, method="kdtree"),
        "ours (matmul)": lambda x, y: chamfer(x, y, method="matmul"),
        "torch.cdist + min": chamfer_cdist,
        "naive broadcast": chamfer_naive,
    }
    ref = run(chamfer_cdist)
    out = {}
    for name, f in forms.items():
        s = timeit(lambda: run(f), repeat)
        v, gx, gy = run(f)
        out[name] = {
            "ms": s * 1e3,
            "max_value_diff": float((v - ref[0]).abs().max()),
            "max_grad_diff": float(max((gx - ref[1]).abs().max(), (gy - ref[2]).abs().max())),
        }
    base = out["torch.cdist + min"]["ms"]
    for v in out.values():
        v["speedup_vs_cdist"] = base / v["ms"]
    return out


def bench_knn(repeat: int) -> dict:
    out = {}
    for n, c, k in ((1024, 3, 20), (1024, 64, 20), (512, 32, 10)):
        x = torch.randn(8, n, c, generator=torch.Generator().manual_seed(c))

        def naive():  # one item at a time keeps the (N, N, C) broadcast in memory bounds
            return torch.cat([knn_naive(x[i:i + 1], k) for i in range(len(x))])

        fast = timeit(lambda: knn(x, k), repeat)
        slow = timeit(naive, 1)
        public = timeit(lambda: knn_public(x, k), repeat)
        ref = naive().sort(-1).values
        same = bool(torch.equal(knn(x, k).sort(-1).values, ref)
                    and torch.equal(knn_public(x, k).sort(-1).values, ref))
        out[f"B=8 N={n} C={c} k={k}"] = {"ours_ms": fast * 1e3, "naive_ms": slow * 1e3, "public_ms": public * 1e3,
                                          "speedup": slow / fast, "speedup_vs_public": public / fast,
                                          "same_neighbours": same}
    return out


def bench_edgeconv(repeat: int) -> dict:
    out = {}
    for n, c, f, k in ((1024, 64, 64, 20), (512, 32, 64, 10)):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(8, n, c, generator=g)
        idx = knn(x, k)
        fast = EdgeConv(c, f, k)
        init_parameters(fast, torch.Generator().manual_seed(1))
        naive = copy.deepcopy(fast)
        naive.naive = True

        def step(m):
            xi = x.clone().requires_grad_()
            y = m(xi, idx)
            y.square().mean().backward()
            return y.detach()

        tf = timeit(lambda: step(fast), repeat)
        tn = timeit(lambda: step(naive), repeat)
        diff = float((step(fast) - step(naive)).abs().max())
        out[f"B=8 N={n} C={c} F={f} k={k}"] = {"ours_ms": tf * 1e3, "naive_ms": tn * 1e3,
                                                "speedup": tn / tf, "max_output_diff": diff}
    return out


def _count_flops(model, x) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        y = model(x)
        chamfer(y, x, method="matmul").mean().backward()
    model.zero_grad(set_to_none=True)
    return float(fc.get_total_flops())


#: the forms of a training step timed by `bench_step`: (EdgeConv/embedding form naive?,
#: kNN as the public code?, Chamfer function)
STEP_FORMS = {
    "ours": (False, False, chamfer),
    # the straightforward autoencoder of the issue: public DGCNN/DCP layers and kNN
    # (full matmul + sorted topk in every layer) and a torch.cdist + min Chamfer
    "public": (True, True, chamfer_cdist),
    # the public layers alone, with our kNN and Chamfer: what the EdgeConv rewrite and
    # the compiled neighbour max/sum buy on their own
    "naive layers": (True, False, chamfer),
}


def bench_step(arch: dict, repeat: int, matmul_gflops: float) -> dict:
    out = {}
    for points in (512, 1024):
        spec = SurrogateSpec.from_config({**arch, "points": points})
        model = SurrogateAE(spec)
        init_parameters(model, torch.Generator().manual_seed(0))
        x = torch.rand(8, points, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
        row = {}
        for name, (naive, public_knn, loss_fn) in STEP_FORMS.items():
            m = copy.deepcopy(model)
            m.set_naive(naive, public_knn=public_knn)
            m.train()
            opt = FlatAdam(m.parameters(), lr=1e-3)  # as fitness.train_surrogate, every form

            def step():
                loss = loss_fn(m(x), x).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            s = timeit(step, repeat)
            # same outputs: a fresh copy with the initial weights, one forward
            a = copy.deepcopy(model)
            a.set_naive(naive, public_knn=public_knn)
            with torch.no_grad():
                y = a(x)
            row[name] = {"s_per_step": s, "iters_per_s": 1 / s, "_y": y}
        y0 = row["ours"].pop("_y")
        for name in STEP_FORMS:
            if name != "ours":
                row[name]["max_output_diff_vs_ours"] = float((row[name].pop("_y") - y0).abs().max())
        # in float64 too: float32 rounding can flip a near-tie neighbour of a dynamic
        # graph, which moves the output by ~1e-3 although both forms compute the same map
        ys = []
        for naive, public_knn in ((False, False), (True, True)):
            a = copy.deepcopy(model).double()
            a.set_naive(naive, public_knn=public_knn)
            with torch.no_grad():
                ys.append(a(x.double()))
        row["max_output_diff_float64"] = float((ys[0] - ys[1]).abs().max())
        flops = _count_flops(copy.deepcopy(model), x)
        # "naive" = the public-code step, the baseline the 3x target is stated against
        row["naive"] = row["public"]
        row["max_output_diff"] = row["public"]["max_output_diff_vs_ours"]
        row["speedup"] = row["public"]["s_per_step"] / row["ours"]["s_per_step"]
        row["speedup_vs_naive_layers"] = row["naive layers"]["s_per_step"] / row["ours"]["s_per_step"]
        row["gflop_per_step_ours"] = flops / 1e9
        row["achieved_gflops_ours"] = flops / 1e9 / row["ours"]["s_per_step"]
        row["matmul_gflops"] = matmul_gflops
        out[f"points={points}"] = row
    return out


def print_table(title: str, rows: list[tuple]) -> None:
    print(f"\n{title}")
    for r in rows:
        print("  " + "  ".join(f"{c:>14}" if not isinstance(c, float) else f"{c:14.3f}" for c in r))


def main_speed(args) -> dict:
    arch = load_preset(args.arch)["surrogate"]
    res: dict = {"threads": torch.get_num_threads(), "arch": args.arch, "surrogate": arch,
                 "load_average": os.getloadavg()}
    mm = bench_matmul(args.repeat)
    res["matmul_gflops"] = mm
    print(f"dense torch.mm 1024^3: {mm:.1f} GFLOP/s  (threads {res['threads']}, load {res['load_average'][0]:.1f})")
    res["chamfer"] = bench_chamfer(args.repeat)
    print_table("Chamfer fwd+bwd, B=8, 1024 vs 1024 points",
                [("form", "ms", "x vs cdist", "value diff", "grad diff")]
                + [(k, v["ms"], v["speedup_vs_cdist"], f"{v['max_value_diff']:.1e}", f"{v['max_grad_diff']:.1e}")
                   for k, v in res["chamfer"].items()])
    res["knn"] = bench_knn(args.repeat)
    print_table("kNN (incl. self), ours vs broadcast+argsort and vs the public code (matmul + sorted topk)",
                [("case", "ours ms", "naive ms", "speedup", "public ms", "x public", "same")]
                + [(k, v["ours_ms"], v["naive_ms"], v["speedup"], v["public_ms"], v["speedup_vs_public"],
                    str(v["same_neighbours"])) for k, v in res["knn"].items()])
    res["edgeconv"] = bench_edgeconv(args.repeat)
    print_table("EdgeConv fwd+bwd, ours vs public form (concat + Conv2d 1x1)",
                [("case", "ours ms", "naive ms", "speedup", "out diff")]
                + [(k, v["ours_ms"], v["naive_ms"], v["speedup"], f"{v['max_output_diff']:.1e}") for k, v in res["edgeconv"].items()])
    res["step"] = bench_step(arch, args.repeat, mm)
    print_table(f"surrogate training step, batch 8, {args.arch} architecture "
                "(public = public DGCNN layers + kNN + torch.cdist Chamfer; naive layers = public layers, our kNN/Chamfer)",
                [("points", "ours s", "public s", "x public", "naive-lay s", "x naive-lay", "ours it/s", "GFLOP/s",
                  "mm GFLOP/s", "diff f32", "diff f64")]
                + [(k, v["ours"]["s_per_step"], v["public"]["s_per_step"], v["speedup"],
                    v["naive layers"]["s_per_step"], v["speedup_vs_naive_layers"], v["ours"]["iters_per_s"],
                    v["achieved_gflops_ours"], v["matmul_gflops"], f"{v['max_output_diff']:.1e}",
                    f"{v['max_output_diff_float64']:.1e}")
                   for k, v in res["step"].items()])
    if not args.no_trial:
        cfg = load_preset("quick", [f"threads={torch.get_num_threads()}"])
        t = run_trial(RANK_POLICIES["mild"], None, cfg, seed=0)
        res["quick_trial"] = {k: t[k] for k in ("fitness", "seconds", "iters_per_s", "timings", "threads")}
        print(f"\nquick trial: {t['seconds']:.1f} s ({t['iters_per_s']:.2f} it/s, "
              f"{cfg['fitness']['iterations']} iterations), fitness {t['fitness']:.3f}")
    res["peak_rss_mb"] = peak_rss_mb()
    print(f"peak RSS {res['peak_rss_mb']:.0f} MB")
    return res


def spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def main_rank(args) -> dict:
    seeds = [int(s) for s in args.seeds.split(",")]
    cfg = load_preset(args.preset, [f"threads={torch.get_num_threads()}", *(args.set or [])])
    names = list(RANK_POLICIES)
    table = np.zeros((len(names), len(seeds)))
    trials = []
    t_all = time.perf_counter()
    for i, name in enumerate(names):
        for j, s in enumerate(seeds):
            r = run_trial(RANK_POLICIES[name], None, cfg, seed=s)
            table[i, j] = r["fitness"]
            trials.append({"policy": name, "labels": RANK_POLICIES[name], "seed": s, "fitness": r["fitness"],
                           "seconds": r["seconds"], "curve": r["curve"]})
            print(f"  {name:>12} seed {s}: fitness {r['fitness']:.3f}  ({r['seconds']:.1f} s)", flush=True)
    pairs = {f"{seeds[a]}-{seeds[b]}": spearman(table[:, a], table[:, b])
             for a in range(len(seeds)) for b in range(a + 1, len(seeds))}
    print_table(f"fitness (Chamfer x1e3 on the bunny), preset {args.preset}",
                [("policy", *[f"seed {s}" for s in seeds], "mean")]
                + [(n, *[float(v) for v in table[i]], float(table[i].mean())) for i, n in enumerate(names)])
    print("\nSpearman rank correlation between seeds: "
          + ", ".join(f"{k}: {v:.3f}" for k, v in pairs.items())
          + f"; mean {np.mean(list(pairs.values())):.3f}, min {min(pairs.values()):.3f}")
    return {"preset": args.preset, "overrides": args.set or [], "threads": torch.get_num_threads(),
            "load_average_end": os.getloadavg(), "policies": RANK_POLICIES, "seeds": seeds,
            "fitness": {n: table[i].tolist() for i, n in enumerate(names)},
            "spearman": pairs, "spearman_mean": float(np.mean(list(pairs.values()))),
            "spearman_min": float(min(pairs.values())), "seconds_total": time.perf_counter() - t_all,
            "trials": trials}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = all cores)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--arch", default="quick", help="preset whose surrogate architecture is timed")
    ap.add_argument("--no-trial", action="store_true", help="skip the quick-trial timing")
    ap.add_argument("--rank", action="store_true", help="measure the policy ranking across seeds instead")
    ap.add_argument("--preset", default="quick", help="preset of the --rank trials")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--set", action="append", help="preset override for --rank (repeatable)")
    ap.add_argument("--out", default=None, help="result JSON (default benchmarks/results/...)")
    args = ap.parse_args(argv)
    from autosynth.device import set_threads

    set_threads(args.threads)
    res = main_rank(args) if args.rank else main_speed(args)
    out = Path(args.out) if args.out else RESULTS / ("bench_fitness_rank.json" if args.rank else "bench_surrogate.json")
    from machine_limit import matmul_reference  # the machine's own matmul rate, this run

    res["machine_limit"] = matmul_reference()
    res["provenance"] = provenance(kind="benchmark", script=Path(__file__).name, argv=sys.argv[1:],
                                   torch=torch.__version__)
    write_json(out, relative_paths(res))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
