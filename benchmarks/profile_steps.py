"""Where a BPNet training step and a surrogate trial spend their time (torch.profiler).

    PYTHONPATH=src python benchmarks/profile_steps.py [--bpnet-preset cpu] [--surrogate-preset quick]
        [--steps 5] [--threads 0] [--top 15]

* BPNet (``--bpnet-preset``, default ``cpu``): a training step of BPNet's network
  (``learned: dgcnn``, one FPFH scale; the preset's own ``learned`` is overridden, since
  ``quick`` and ``cpu`` train the FPFH metric, whose step is milliseconds) as ``autosynth
  train`` runs it (normalise, `NetSpec.loss`, backward, Adam) on pairs of the preset, split
  into stages: pair making and the dense FPFH features (timed per batch,
  made in a DataLoader worker during training), DGCNN embedding, transformer, scores
  and Sinkhorn, labels + loss (``record_function`` ranges inside the forward), backward,
  optimiser; and one validation pass (the preset's ``val_pairs``, eval mode, pose head)
  amortised over ``val_every`` steps.
* Surrogate (``--surrogate-preset``, default ``quick``): one trial's stages: D_syn
  generation, training steps (forward split into kNN, EdgeConv layers, embedding,
  decoder, Chamfer; backward; optimiser), scoring D_tgt; the per-step times are
  scaled to the trial's ``fitness.iterations``.
* For both: the operators taking the most self time (forward and backward ops), and the
  FLOPs per step against the machine's dense matmul rate (`machine_limit`).

Writes ``benchmarks/results/profile.json``; docs/profile.md quotes it.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / "src"))  # after PYTHONPATH: profile another tree with PYTHONPATH=OTHER/src
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine_limit import achieved, count_flops, describe, matmul_reference  # noqa: E402


def _op_table(prof, top: int, total_s: float) -> list[dict]:
    """The ``top`` operators by self CPU time: name, ms per step, share of the step."""
    rows = []
    for e in prof.key_averages():
        if e.key.startswith("stage:") or e.key.startswith("ProfilerStep"):
            continue
        rows.append((e.self_cpu_time_total / 1e3, e.key, e.count))
    rows.sort(reverse=True)
    return [{"op": k, "self_ms": ms, "calls": c, "share": ms / 1e3 / total_s} for ms, k, c in rows[:top]]


def _stage_table(prof, steps: int) -> dict[str, float]:
    """Seconds per step of each ``stage:`` range (their CPU total, nested ones included)."""
    out = {}
    for e in prof.key_averages():
        if e.key.startswith("stage:"):
            out[e.key[6:]] = e.cpu_time_total / 1e6 / steps
    return out


def _label(module, name: str) -> None:
    """Open a ``stage:<name>`` profiler range around every forward call of ``module``."""
    from torch.profiler import record_function

    def pre(m, args):
        m._stage_rf = record_function(f"stage:{name}")
        m._stage_rf.__enter__()

    def post(m, args, out):
        m._stage_rf.__exit__(None, None, None)

    module.register_forward_pre_hook(pre)
    module.register_forward_hook(post)


def profile_bpnet(preset: str, steps: int, top: int, lim: dict, threads: int) -> dict:
    import torch
    from bench_registration import BATCH_KEYS, _features, _meshes
    from torch.profiler import ProfilerActivity, profile, record_function

    from autosynth import seeding
    from autosynth.config import load_preset
    from autosynth.registration.learned import models
    from autosynth.registration.learned.train import evaluate_pairs, train_config
    from autosynth.registration.pairs.datasets import PairDataset
    from autosynth.registration.pairs.make import PairConfig

    cfg = load_preset(preset)
    reg = cfg["registration"]
    pcfg = PairConfig.from_config(reg["pairs"])
    tcfg = train_config(reg.get("train"))
    spec = models.get_net("bpnet")
    # the DGCNN step is what this benchmark times (`cpu`/`quick` train `learned: fpfh_metric`,
    # on two FPFH scales, which the DGCNN path does not read): one scale, as bench_speed times it
    ncfg = models.net_config("bpnet", {**reg["bpnet"], "learned": "dgcnn", "fpfh_scales": [1.0]})
    B = int(tcfg["batch_size"])
    model = models.init_weights(spec.build(ncfg), 0)
    _label(model, "bpnet.forward")
    _label(model.emb, "bpnet.dgcnn")
    _label(model.pointer, "bpnet.transformer")
    opt = torch.optim.Adam(model.parameters(), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"]), foreach=True)
    dense = models.dense_features_for(ncfg)
    ds = PairDataset(_meshes(), pcfg, 0, features=dense)
    ds[10**6]  # warm-up
    t0 = time.perf_counter()
    items = [ds[i] for i in range(B * (steps + 1))]
    pair_batch_s = (time.perf_counter() - t0) / (steps + 1)
    # the dense features alone: the same pairs made without them
    ds_plain = PairDataset(_meshes(), pcfg, 0)
    t0 = time.perf_counter()
    for i in range(B):
        ds_plain[i]
    plain_batch_s = time.perf_counter() - t0
    batches = [{k: torch.stack([it[k] for it in items[s * B:(s + 1) * B]]) for k in BATCH_KEYS if k in items[0]}
               for s in range(steps + 1)]
    val_pairs = [ds.pair(10**7 + i) for i in range(int(tcfg["val_pairs"]))]

    def step(b, s):
        src, tgt, pose = b["source"].float(), b["target"].float(), b["pose"].float()
        n = models.normalise(src, tgt)
        R = pose[:, :3, :3]
        t_n = models.normalise_pose(R, pose[:, :3, 3], n)
        with record_function("stage:forward+loss"):
            value, _ = spec.loss(model, n.src, n.tgt, R, t_n, seeding.torch_generator(0, "step", s), **_features(b, torch.float32))
        opt.zero_grad(set_to_none=True)
        with record_function("stage:backward"):
            value.backward()
        with record_function("stage:optimiser"):
            opt.step()

    model.train()
    step(batches[0], 0)  # warm-up
    flops = count_flops(lambda: step(batches[0], 0))
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for s, b in enumerate(batches[1:], 1):
            step(b, s)
        step_s = (time.perf_counter() - t0) / steps
    stages = _stage_table(prof, steps)
    with profile(activities=[ProfilerActivity.CPU]) as vprof:
        t0 = time.perf_counter()
        with record_function("stage:validation"):
            evaluate_pairs(spec, model, val_pairs)
        val_s = time.perf_counter() - t0
    every = int(tcfg["val_every"])
    vstages = _stage_table(vprof, 1)
    fwd = stages.get("bpnet.forward", 0.0)
    per_step = {
        "pair making (without features)": plain_batch_s,
        "dense FPFH features": max(pair_batch_s - plain_batch_s, 0.0),
        "DGCNN embedding (forward)": stages.get("bpnet.dgcnn", 0.0),
        "transformer (forward)": stages.get("bpnet.transformer", 0.0),
        "scores + Sinkhorn (forward)": fwd - stages.get("bpnet.dgcnn", 0.0) - stages.get("bpnet.transformer", 0.0),
        "labels + NLL loss": stages.get("forward+loss", 0.0) - fwd,
        "backward": stages.get("backward", 0.0),
        "optimiser": stages.get("optimiser", 0.0),
        f"validation ({len(val_pairs)} pairs / {every} steps)": val_s / every,
    }
    return {
        "preset": preset, "batch_size": B, "points": [pcfg.source_points, pcfg.target_points], "net_config": ncfg,
        "step_s": step_s, "pair_batch_s": pair_batch_s, "validation_s": val_s, "val_every": every,
        "per_step_s": per_step, "validation_stages_s": vstages,
        "ops": _op_table(prof, top, step_s * steps), "validation_ops": _op_table(vprof, 8, val_s),
        "achieved": achieved(flops, step_s, lim, threads),
        "note": f"pair making runs in DataLoader workers during training (the preset's workers: {tcfg['workers']})",
    }


def profile_surrogate(preset: str, steps: int, top: int, lim: dict, threads: int) -> dict:
    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    from autosynth import seeding
    from autosynth.config import load_preset
    from autosynth.fitness.training import evaluate_chamfer
    from autosynth.nn.chamfer import chamfer
    from autosynth.nn.flat_adam import FlatAdam
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters
    from autosynth.policy import as_policy
    from autosynth.synth import generate_points
    from autosynth.target import make_target

    cfg = load_preset(preset)
    fit, spec = cfg["fitness"], SurrogateSpec.from_config(cfg["surrogate"])
    B, iters = int(fit["batch_size"]), int(fit["iterations"])
    pol = as_policy("2,1,1,1,1,1,2,2,2,1,1")
    t0 = time.perf_counter()
    d_syn = generate_points(pol, int(fit["num_shapes"]), spec.points, 0)
    gen_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    tg = cfg["target"]
    d_tgt = make_target(tg["path"], int(tg["rotations"]), int(tg["points"]), int(tg.get("seed", 0) or 0))
    target_s = time.perf_counter() - t0
    model = init_parameters(SurrogateAE(spec), seeding.torch_generator(0, "init"))
    opt = FlatAdam(model.parameters(), lr=float(fit["lr"]))  # as fitness.train_surrogate
    x_all = torch.from_numpy(np.asarray(d_syn, dtype=np.float32))
    rng = np.random.default_rng(0)
    for i, conv in enumerate(model.encoder.convs):
        _label(conv, f"edgeconv {i} (forward)")
    _label(model.encoder, "encoder DGCNN incl. kNN (forward)")
    _label(model.encoder.embed, "embedding (forward)")
    _label(model.decoder, "decoder (forward)")

    def step():
        batch = x_all[torch.from_numpy(rng.choice(len(x_all), B, replace=False))]
        with record_function("stage:forward"):
            rec = model(batch)
        with record_function("stage:chamfer"):
            loss = chamfer(rec, batch).mean()
        opt.zero_grad(set_to_none=True)
        with record_function("stage:backward"):
            loss.backward()
        with record_function("stage:optimiser"):
            opt.step()

    model.train()
    step()
    flops = count_flops(step)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        step_s = (time.perf_counter() - t0) / steps
    stages = _stage_table(prof, steps)
    t0 = time.perf_counter()
    evaluate_chamfer(model, d_tgt, int(fit.get("eval_batch", 25)))
    n_train_eval = int(fit.get("train_eval_shapes", 0) or 0)
    if n_train_eval:
        evaluate_chamfer(model, d_syn[:n_train_eval], int(fit.get("eval_batch", 25)))
    eval_s = time.perf_counter() - t0
    layers = {k: v for k, v in stages.items() if k.startswith("edgeconv")}
    enc = stages.get("encoder DGCNN incl. kNN (forward)", 0.0)
    emb, dec = stages.get("embedding (forward)", 0.0), stages.get("decoder (forward)", 0.0)
    per_step = {"kNN graphs (forward)": enc - sum(layers.values()) - emb, **layers, "embedding (forward)": emb,
                "pooling + latent (forward)": stages.get("forward", 0.0) - enc - dec, "decoder (forward)": dec,
                "chamfer": stages.get("chamfer", 0.0), "backward": stages.get("backward", 0.0),
                "optimiser": stages.get("optimiser", 0.0)}
    trial = {"target": target_s, "generate D_syn": gen_s, f"train ({iters} steps)": step_s * iters, "score": eval_s}
    return {"preset": preset, "batch_size": B, "points": spec.points, "iterations": iters, "step_s": step_s,
            "per_step_s": per_step, "trial_s": trial, "trial_total_s": sum(trial.values()),
            "ops": _op_table(prof, top, step_s * steps), "achieved": achieved(flops, step_s, lim, threads)}


def _print(title: str, table: dict[str, float], total: float) -> None:
    print(f"\n{title}")
    for k, v in table.items():
        print(f"  {k:46s} {1e3 * v:10.1f} ms  {100 * v / total:5.1f}%")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bpnet-preset", default="cpu")
    ap.add_argument("--surrogate-preset", default="quick")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = all cores)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "profile.json"))
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", category=UserWarning)
    from autosynth.device import set_threads
    from autosynth.io import provenance, relative_paths, write_json

    threads = set_threads(args.threads)
    lim = matmul_reference()
    print(f"{threads} thread(s); {describe(lim)}")
    res = {"threads": threads, "steps": args.steps, "machine_limit": lim}
    res["bpnet"] = b = profile_bpnet(args.bpnet_preset, args.steps, args.top, lim, threads)
    tot = sum(b["per_step_s"].values())
    _print(f"BPNet training step, preset {args.bpnet_preset} (step {b['step_s']:.3f} s; {tot:.3f} s with pairs and validation)",
           b["per_step_s"], tot)
    for o in b["ops"]:
        print(f"    {o['op'][:50]:50s} {o['self_ms'] / args.steps:9.1f} ms/step {100 * o['share']:5.1f}%")
    res["surrogate"] = s = profile_surrogate(args.surrogate_preset, args.steps, args.top, lim, threads)
    _print(f"surrogate training step, preset {args.surrogate_preset} ({s['step_s'] * 1e3:.1f} ms)", s["per_step_s"], s["step_s"])
    for o in s["ops"]:
        print(f"    {o['op'][:50]:50s} {o['self_ms'] / args.steps:9.2f} ms/step {100 * o['share']:5.1f}%")
    _print(f"surrogate trial ({s['trial_total_s']:.1f} s)", s["trial_s"], s["trial_total_s"])
    for name, r in (("BPNet step", b), ("surrogate step", s)):
        a = r["achieved"]
        print(f"{name}: {a['flops_per_step'] / 1e9:.3f} GFLOP, {a['gflops_achieved']:.1f} GFLOP/s = "
              f"{100 * a['fraction_of_limit']:.1f}% of the {threads}-thread matmul rate")
    res["machine_limit_end"] = matmul_reference()
    res["provenance"] = provenance(kind="benchmark", name="profile_steps")
    write_json(args.out, relative_paths(copy.deepcopy(res)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
