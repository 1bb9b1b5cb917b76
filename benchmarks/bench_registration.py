"""Registration networks on CPU: training speed, inference latency, memory, cost vs the surrogate.

    PYTHONPATH=src python benchmarks/bench_registration.py [--preset quick] [--steps 5]
        [--runs RUN_FOLDER ...] [--threads 0]

Measures, in one process and one run (so the ratios compare like with like):

* the machine's dense float32 matmul rate with one thread and with all cores, before and
  after the steps (`machine_limit`, ``machine_limit`` / ``machine_limit_end``), and for
  every training step its FLOPs (``torch.utils.flop_counter``) and the achieved GFLOP/s
  as a fraction of that rate (``achieved``);

* BPNet and IDAM training iterations/s at the preset's sizes, BPNet's next to its
  reference twin (``set_naive(True)``: the layers as the public code writes them,
  separate Match Normalization and BatchNorm passes, log-domain Sinkhorn) on the same
  batches, steps interleaved, with the ratio and the largest output / gradient
  difference of the two forms on the same weights (float32 and float64; with ``features:
  fpfh_dense`` the pairs carry their dense-cloud FPFH, as in training); (batch, points, widths),
  inference ms per pair (batch 1, eval mode, through the `Registrar`, resampling
  included), pair generation rate, peak RSS after each phase;
* one surrogate training step (the DGCNN autoencoder of `autosynth.nn.surrogate`, the
  preset's ``surrogate``/``fitness`` sizes) and the cost ratio of one BPNet step to one
  surrogate step; the per-trial ratio multiplies by the iteration counts
  (``registration.train.iterations`` vs ``fitness.iterations``). The paper's 4056x
  concerns whole trials (BPNet trained to convergence vs one surrogate trial).
* with ``--runs``: accuracy of trained run folders on their held-out pairs
  (``val_pairs.h5``): the untrained network (step 0 of the run), the best checkpoint,
  the best checkpoint refined by ICP, plain ICP from the identity and ICP from a
  centroid-aligned start (Open3D point-to-point, 50 iterations, correspondence
  distance = the object diameter).

Prints a table and writes ``benchmarks/results/registration.json``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine_limit import achieved, count_flops, describe, matmul_reference  # noqa: E402


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _meshes():
    import trimesh

    from autosynth.registration.pairs.meshes import normalise_mesh

    return [normalise_mesh(m) for m in (trimesh.creation.box(extents=(1.0, 0.6, 0.3)), trimesh.creation.cone(0.5, 1.0),
                                        trimesh.creation.torus(1.0, 0.3), trimesh.creation.icosphere(2))]


def bench_net(name: str, cfg: dict, steps: int, seed: int = 0) -> dict:
    import torch

    from autosynth import seeding
    from autosynth.registration.learned import models
    from autosynth.registration.pairs.datasets import PairDataset
    from autosynth.registration.pairs.make import PairConfig

    reg = cfg["registration"]
    pcfg = PairConfig.from_config(reg["pairs"])
    B = int(reg["train"]["batch_size"])
    spec = models.get_net(name)
    ncfg = models.net_config(name, reg[name])
    torch.manual_seed(seed)
    model = spec.build(ncfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    # features: fpfh_dense: the FPFH of the dense clouds is made with each pair, as in training
    ds = PairDataset(_meshes(), pcfg, seed, features=models.dense_features_for(ncfg))
    ds[10**6]  # warm-up (Open3D import, first ray cast)
    t0 = time.perf_counter()
    items = [ds[i] for i in range(B * (steps + 1))]
    pair_s = (time.perf_counter() - t0) / len(items)
    batches = [
        {k: torch.stack([it[k] for it in items[s * B:(s + 1) * B]]) for k in BATCH_KEYS if k in items[0]}
        for s in range(steps + 1)
    ]
    import copy

    naive_able = hasattr(model, "set_naive")
    ref = copy.deepcopy(model) if naive_able else None
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-3) if naive_able else None
    if naive_able:
        ref.set_naive(True)
    agree = _agreement(model, spec, batches[0], seed) if naive_able else None

    def one_step(net, optimizer, s, b):
        t0 = time.perf_counter()
        src, tgt, pose = b["source"].float(), b["target"].float(), b["pose"].float()
        n = models.normalise(src, tgt)
        R = pose[:, :3, :3]
        loss, _ = spec.loss(net, n.src, n.tgt, R, models.normalise_pose(R, pose[:, :3, 3], n), seeding.torch_generator(seed, s),
                            **_features(b, torch.float32))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return time.perf_counter() - t0

    times, ref_times = [], []
    model.train()
    for s, b in enumerate(batches):  # reference and fast steps interleaved, so load changes hit both
        dt = one_step(model, opt, s, b)
        dr = one_step(ref, ref_opt, s, b) if naive_able else None
        if s:  # the first step is warm-up
            times.append(dt)
            if dr is not None:
                ref_times.append(dr)
    rss_train = _rss_mb()
    flop_net = copy.deepcopy(model)
    flops = count_flops(lambda: one_step(flop_net, torch.optim.Adam(flop_net.parameters(), lr=1e-3), 0, batches[0]))
    ckpt = {"net_config": ncfg, "pair_config": {"source_points": pcfg.source_points, "target_points": pcfg.target_points,
                                                 "voxel": pcfg.voxel}}
    registrar = models.LearnedRegistrar(spec, model.eval(), ckpt)
    rng = np.random.default_rng(0)
    src = rng.normal(scale=0.05, size=(3000, 3))
    tgt = src[:1500] + [0.0, 0.0, 0.6]
    registrar.register(src, tgt)  # warm-up
    inf = []
    for _ in range(5):
        t0 = time.perf_counter()
        registrar.register(src, tgt)
        inf.append(time.perf_counter() - t0)
    return {
        "net": name,
        "batch_size": B,
        "points": [pcfg.source_points, pcfg.target_points],
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "train_step_s": float(np.median(times)),
        "train_iters_per_s": float(1.0 / np.median(times)),
        "train_step_s_range": [float(np.min(times)), float(np.max(times))],
        "reference_step_s": float(np.median(ref_times)) if ref_times else None,
        "reference_step_s_range": [float(np.min(ref_times)), float(np.max(ref_times))] if ref_times else None,
        "speedup_vs_reference": float(np.median(ref_times) / np.median(times)) if ref_times else None,
        "flops_per_step": flops,
        "agreement": agree,
        "inference_ms_per_pair": float(1000 * np.median(inf)),
        "pair_ms": float(1000 * pair_s),
        "peak_rss_mb_after": max(rss_train, _rss_mb()),
    }


#: what a benchmark batch holds (the features only with ``features: fpfh_dense``)
BATCH_KEYS = ("source", "target", "pose", "source_features", "target_features")


def _features(batch: dict, dtype) -> dict:
    """``features=`` keyword of `NetSpec.loss` / the forward for a batch, {} without features."""
    if "source_features" not in batch:
        return {}
    return {"features": (batch["source_features"].to(dtype), batch["target_features"].to(dtype))}


def _agreement(model, spec, batch, seed: int) -> dict:
    """Fast form vs its reference twin on the same weights and batch: largest difference of
    the loss, the network output and every parameter gradient, in float32 and float64."""
    import copy

    import torch

    from autosynth import seeding
    from autosynth.registration.learned import models

    out = {}
    for dtype in (torch.float32, torch.float64):
        res = []
        for naive in (False, True):
            net = copy.deepcopy(model).to(dtype)
            net.set_naive(naive)
            net.train()
            src, tgt, pose = (batch[k].to(dtype) for k in ("source", "target", "pose"))
            n = models.normalise(src, tgt)
            R = pose[:, :3, :3]
            feats = _features(batch, dtype)
            log_p = net(n.src, n.tgt, **feats)
            loss, _ = spec.loss(net, n.src, n.tgt, R, models.normalise_pose(R, pose[:, :3, 3], n),
                                seeding.torch_generator(seed, 0), **feats)
            loss.backward()
            res.append((float(loss), log_p.detach(), {k: p.grad for k, p in net.named_parameters()}))
        (l1, o1, g1), (l2, o2, g2) = res
        name = "float32" if dtype == torch.float32 else "float64"
        out[name] = {"loss_diff": abs(l1 - l2), "output_max_diff": float((o1 - o2).abs().max()),
                     "grad_max_rel_diff": max(float((g1[k] - g2[k]).abs().max() / (g2[k].abs().max() + 1e-12)) for k in g1)}
    return out


def bench_surrogate(cfg: dict, steps: int, seed: int = 0) -> dict | None:
    """Seconds of one surrogate training step (forward, Chamfer, backward, Adam) at the
    preset's sizes, and its FLOPs."""
    try:
        import torch

        from autosynth.nn.chamfer import chamfer
        from autosynth.nn.surrogate import build_surrogate
    except ImportError as e:  # the surrogate module is another subsystem
        return {"error": f"surrogate not available: {e}"}
    torch.manual_seed(seed)
    model = build_surrogate(cfg["surrogate"])
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    B, P = int(cfg["fitness"]["batch_size"]), int(cfg["surrogate"]["points"])
    g = torch.Generator().manual_seed(seed)
    times = []

    def step(x):
        loss = chamfer(model(x), x).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    for s in range(steps + 1):
        x = torch.nn.functional.normalize(torch.randn(B, P, 3, generator=g), dim=-1)
        t0 = time.perf_counter()
        step(x)
        if s:
            times.append(time.perf_counter() - t0)
    flops = count_flops(lambda: step(x))
    return {"batch_size": B, "points": P, "train_step_s": float(np.median(times)),
            "train_step_s_range": [float(np.min(times)), float(np.max(times))], "flops_per_step": flops,
            "iterations_per_trial": int(cfg["fitness"]["iterations"])}


def icp_pose(src: np.ndarray, tgt: np.ndarray, init: np.ndarray, max_dist: float) -> np.ndarray:
    from autosynth.registration.baselines.features import icp

    return icp(src, tgt, init, max_dist, iterations=50).pose


def accuracy(run: Path) -> dict:
    from autosynth.registration.learned import models
    from autosynth.registration.learned.train import evaluate_pairs, pose_metrics
    from autosynth.registration.pairs.cache import read_pairs

    m = json.loads((run / "metrics.json").read_text())
    pairs = read_pairs(run / "val_pairs.h5")
    spec, model, ck = models.load_network(run / models.BEST)
    best, pred = evaluate_pairs(spec, model, pairs)
    # the untrained state, rebuilt exactly as train() initialises it (same seed)
    import torch

    from autosynth import seeding

    torch.manual_seed(seeding.derive_int(int(m["seed"]), "init"))
    untrained, _ = evaluate_pairs(spec, spec.build(models.net_config(spec.name, ck["net_config"])), pairs)
    gt = np.stack([p.pose for p in pairs])
    scale = np.array([p.info["scale"] for p in pairs])
    ident, cent, refined = [], [], []
    for p, T in zip(pairs, pred):
        d = 2 * p.info["scale"]  # object diameter
        ident.append(icp_pose(p.source, p.target, np.eye(4), d))
        T0 = np.eye(4)
        T0[:3, 3] = p.target.mean(0) - p.source.mean(0)
        cent.append(icp_pose(p.source, p.target, T0, d))
        refined.append(icp_pose(p.source, p.target, T, d))
    return {
        "run": str(run), "net": m["net"], "steps": m["steps"], "train_seconds": m["seconds"],
        "untrained": untrained, "untrained_logged": m["untrained"], "trained_best": best,
        "icp_identity": pose_metrics(np.stack(ident), gt, scale),
        "icp_centroid": pose_metrics(np.stack(cent), gt, scale),
        "trained_icp": pose_metrics(np.stack(refined), gt, scale),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--steps", type=int, default=5, help="timed training steps per network (after one warm-up)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = all cores)")
    ap.add_argument("--batch", type=int, default=0, help="override registration.train.batch_size (0 = the preset's)")
    ap.add_argument("--runs", nargs="*", default=[], help="training run folders to score on their held-out pairs")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "registration.json"))
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", category=UserWarning)

    from autosynth.config import load_preset
    from autosynth.device import set_threads
    from autosynth.io import provenance, relative_paths, write_json

    threads = set_threads(args.threads)
    cfg = load_preset(args.preset)
    cfg["registration"]["bpnet"]["learned"] = "dgcnn"  # the DGCNN step is what this benchmark times (`cpu`/`quick` train `learned: fpfh_metric`)
    if args.batch:
        cfg["registration"]["train"]["batch_size"] = int(args.batch)
    res: dict = {"preset": args.preset, "threads": threads, "steps": args.steps}
    res["machine_limit"] = lim = matmul_reference()  # the machine's own rate, this run
    res["nets"] = {n: bench_net(n, cfg, args.steps) for n in ("bpnet", "idam")}
    sur = bench_surrogate(cfg, args.steps)
    res["surrogate"] = sur
    for r in [*res["nets"].values(), sur]:
        if r and "train_step_s" in r:
            r["achieved"] = achieved(r["flops_per_step"], r["train_step_s"], lim, threads)
    res["machine_limit_end"] = matmul_reference()  # again after the steps: the load moves
    print(f"preset {args.preset}, {threads} thread(s), CPU; {describe(lim)}; at the end {describe(res['machine_limit_end'])}")
    print(f"{'net':6} {'batch':>5} {'points':>9} {'params':>9} {'step s':>8} {'ref s':>8} {'x ref':>6} {'it/s':>7} "
          f"{'infer ms':>9} {'pair ms':>8} {'RSS MB':>7}")
    for r in res["nets"].values():
        ref = f"{r['reference_step_s']:8.3f} {r['speedup_vs_reference']:6.2f}" if r["reference_step_s"] else f"{'-':>8} {'-':>6}"
        print(f"{r['net']:6} {r['batch_size']:5d} {str(r['points'][0]) + '/' + str(r['points'][1]):>9} {r['parameters']:9d} "
              f"{r['train_step_s']:8.3f} {ref} {r['train_iters_per_s']:7.2f} {r['inference_ms_per_pair']:9.1f} {r['pair_ms']:8.1f} "
              f"{r['peak_rss_mb_after']:7.0f}")
        if r["agreement"]:
            a = r["agreement"]
            print(f"       fast vs reference form: output diff {a['float32']['output_max_diff']:.1e} (float32) / "
                  f"{a['float64']['output_max_diff']:.1e} (float64), gradient rel. diff {a['float64']['grad_max_rel_diff']:.1e} (float64)")
        x = r["achieved"]
        print(f"       {x['flops_per_step'] / 1e9:.2f} GFLOP per step: {x['gflops_achieved']:.2f} GFLOP/s, "
              f"{100 * x['fraction_of_limit']:.1f}% of the matmul rate at {threads} thread(s)")
    if sur and "train_step_s" in sur:
        b = res["nets"]["bpnet"]["train_step_s"]
        it_reg = int(cfg["registration"]["train"]["iterations"])
        res["ratio_bpnet_step_to_surrogate_step"] = b / sur["train_step_s"]
        res["ratio_bpnet_run_to_surrogate_trial"] = (b * it_reg) / (sur["train_step_s"] * sur["iterations_per_trial"])
        x = sur["achieved"]
        print(f"surrogate step {sur['train_step_s']:.4f} s (batch {sur['batch_size']}, {sur['points']} points, "
              f"{x['flops_per_step'] / 1e9:.3f} GFLOP, {100 * x['fraction_of_limit']:.1f}% of the matmul rate); "
              f"BPNet/surrogate per step {res['ratio_bpnet_step_to_surrogate_step']:.1f}x, per trial "
              f"({it_reg} vs {sur['iterations_per_trial']} iterations) {res['ratio_bpnet_run_to_surrogate_trial']:.1f}x")
    elif sur:
        print(sur["error"])
    if args.runs:
        res["accuracy"] = [accuracy(Path(r)) for r in args.runs]
        print(f"\n{'run':28} {'method':14} {'R@5':>5} {'R@10':>5} {'R@20':>5} {'rot med':>8} {'t med rel':>9}")
        for a in res["accuracy"]:
            for key in ("untrained", "trained_best", "trained_icp", "icp_identity", "icp_centroid"):
                m = a[key]
                print(f"{Path(a['run']).name:28} {key:14} {m['R@5deg']:5.2f} {m['R@10deg']:5.2f} {m['R@20deg']:5.2f} "
                      f"{m['rot_median_deg']:8.1f} {m['trans_median_rel']:9.3f}")
    res["peak_rss_mb"] = _rss_mb()
    res["provenance"] = provenance(kind="benchmark", name="registration")
    write_json(args.out, relative_paths(res))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
