"""This tree's training steps against another commit's, in one run, steps interleaved.

    git worktree add ../autosynth-base 1ee8098          # the baseline, once
    PYTHONPATH=src python benchmarks/bench_speed.py --baseline ../autosynth-base/src \\
        [--steps 8] [--iterations 100] [--trials 1] [--threads 1]

(``make bench`` runs it without a baseline: it then says so and does nothing.)

Two worker processes, one importing ``autosynth`` from this tree (``new``), one from
``--baseline`` (``base``), each build the same network from the same seed and get the same
batches (made once here). The parent asks them for one step at a time, alternately, so a
change of load on the shared machine hits both forms alike; only one computes at a time.

* BPNet at the ``--bpnet-preset`` sizes (default ``cpu``: the preset's batch, points and
  widths, ``features: fpfh_dense``): seconds per training step (normalise, loss,
  backward, Adam as ``autosynth train`` runs it), and the largest differences between the
  two trees' loss, log-assignment and parameter gradients on the same weights and batch
  (float32 and float64).
* Surrogate at the ``--surrogate-preset`` sizes (default ``quick``): seconds of
  ``--iterations`` steps of `autosynth.fitness.training.train_surrogate` on the same D_syn, the
  largest difference of the trained weights, and with ``--trials`` > 0 whole quick
  trials (`run_trial`: D_syn, training, scoring) with their fitness, bitwise compared.
  ``--trial-set KEY=VALUE`` (repeatable) overrides this tree's trial config only, so that
  both trees run the same recipe when this tree's preset has changed: since 2026-12-24
  ``quick`` trains twice for 500 iterations and scores held-out shapes, and 1ee8098's
  trial is ``--trial-set fitness.iterations=1000 --trial-set fitness.repeats=1
  --trial-set fitness.tail=1 --trial-set fitness.holdout=0 --trial-set
  fitness.score=target``.
* The machine's dense matmul rate before and after (`machine_limit`), and the FLOPs per
  step with the achieved fraction of that rate.

Writes ``benchmarks/results/speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine_limit import achieved, count_flops, describe, matmul_reference  # noqa: E402

POLICY = "2,1,1,1,1,1,2,2,2,1,1"  # bench_surrogate.py's "mild"


# ----------------------------------------------------------------------------- worker side
def _worker(threads: int) -> None:
    """Serve commands on stdin, one JSON per line, answer one JSON line each."""
    import torch

    try:  # the tree's own thread setting, with whatever else it does for a training process
        from autosynth.device import set_threads

        set_threads(threads)
    except ImportError:
        torch.set_num_threads(threads)
    state: dict = {}
    for line in sys.stdin:
        cmd = json.loads(line)
        try:
            out = _serve(cmd, state)
        except Exception as e:  # noqa: BLE001 - reported to the parent
            out = {"error": f"{type(e).__name__}: {e}"}
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()


def _bpnet_parts(state, dtype):
    import torch

    from autosynth.registration.learned import models

    b = state["batches"][state["i"] % len(state["batches"])]
    src, tgt, pose = (b[k].to(dtype) for k in ("source", "target", "pose"))
    n = models.normalise(src, tgt)
    R = pose[:, :3, :3]
    extra = {}
    if "source_features" in b:
        extra["features"] = (b["source_features"].to(dtype), b["target_features"].to(dtype))
    return n, R, models.normalise_pose(R, pose[:, :3, 3], n), extra, torch


def _serve(cmd: dict, state: dict) -> dict:
    import torch

    op = cmd["op"]
    if op == "where":
        import autosynth

        return {"autosynth": str(Path(autosynth.__file__).resolve().parent)}
    if op == "bpnet_setup":
        from autosynth.config import load_preset
        from autosynth.registration.learned import models

        cfg = load_preset(cmd["preset"])
        spec = models.get_net("bpnet")
        # the parent's section (`_dgcnn_section`), less the keys this tree predates
        known = cfg["registration"]["bpnet"]
        ncfg = models.net_config("bpnet", {k: v for k, v in cmd["bpnet"].items() if k in known})
        model = models.init_weights(spec.build(ncfg), 0)
        state.update(spec=spec, model=model, batches=torch.load(cmd["batches"]), i=0,
                     opt=torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4, foreach=True))
        torch.save(model.state_dict(), cmd["weights"]) if cmd.get("weights") else None
        return {"parameters": sum(p.numel() for p in model.parameters())}
    if op == "bpnet_step":
        n, R, t_n, extra, _ = _bpnet_parts(state, torch.float32)
        model, opt = state["model"], state["opt"]
        model.train()
        t0 = time.perf_counter()
        value, _ = state["spec"].loss(model, n.src, n.tgt, R, t_n, None, **extra)
        opt.zero_grad(set_to_none=True)
        value.backward()
        opt.step()
        state["i"] += 1
        return {"seconds": time.perf_counter() - t0, "loss": float(value.detach())}
    if op == "bpnet_flops":
        import copy

        net = copy.deepcopy(state["model"])
        n, R, t_n, extra, _ = _bpnet_parts(state, torch.float32)

        def run():
            v, _ = state["spec"].loss(net, n.src, n.tgt, R, t_n, None, **extra)
            v.backward()

        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as fc:
            run()
        return {"flops": int(fc.get_total_flops())}
    if op == "bpnet_dump":  # loss, output and gradients on the given weights, first batch
        from autosynth.registration.learned import models

        net = state["spec"].build(state["model"].cfg)
        net.load_state_dict(torch.load(cmd["weights"]))
        dtype = getattr(torch, cmd["dtype"])
        net = net.to(dtype).train()
        if cmd.get("naive"):
            net.set_naive(True)
        keep = state["i"]
        state["i"] = 0
        n, R, t_n, extra, _ = _bpnet_parts(state, dtype)
        state["i"] = keep
        log_p = net(n.src, n.tgt, **({"features": extra["features"]} if extra else {}))
        value, _ = state["spec"].loss(net, n.src, n.tgt, R, t_n, None, **extra)
        value.backward()
        torch.save({"loss": value.detach(), "log_p": log_p.detach(),
                    "grads": {k: p.grad for k, p in net.named_parameters() if p.grad is not None}}, cmd["out"])
        return {"ok": True}
    if op == "surrogate_setup":
        from autosynth import seeding
        from autosynth.config import load_preset
        from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters

        cfg = load_preset(cmd["preset"])
        spec = SurrogateSpec.from_config(cfg["surrogate"])
        state.update(cfg=cfg, sspec=spec, data=np.load(cmd["data"]),
                     make=lambda: init_parameters(SurrogateAE(spec), seeding.torch_generator(0, "init")))
        return {"ok": True}
    if op == "surrogate_train":
        from autosynth.fitness.training import train_surrogate

        model = state["make"]()
        fit = state["cfg"]["fitness"]
        t0 = time.perf_counter()
        tr = train_surrogate(model, state["data"], iterations=int(cmd["iterations"]), batch_size=int(fit["batch_size"]),
                             lr=float(fit["lr"]), seed=1)
        s = time.perf_counter() - t0
        if cmd.get("weights"):
            torch.save(model.state_dict(), cmd["weights"])
        return {"seconds": s, "final_loss": tr["final_loss"]}
    if op == "surrogate_flops":
        from autosynth.nn.chamfer import chamfer

        model = state["make"]()
        x = torch.from_numpy(np.asarray(state["data"][: int(state["cfg"]["fitness"]["batch_size"])], dtype=np.float32))

        def run():
            chamfer(model(x), x).mean().backward()

        return {"flops": count_flops(run)}
    if op == "trial":
        from autosynth.config import load_preset
        from autosynth.fitness import run_trial

        cfg = load_preset(cmd["preset"], [f"threads={torch.get_num_threads()}", *cmd.get("sets", [])])
        r = run_trial(POLICY, None, cfg, seed=int(cmd["seed"]))
        return {k: r[k] for k in ("fitness", "seconds", "iters_per_s", "timings")}
    raise ValueError(f"unknown op {op!r}")


# ----------------------------------------------------------------------------- parent side
class Worker:
    def __init__(self, name: str, src: str, threads: int):
        env = dict(os.environ, PYTHONPATH=src, AUTOSYNTH_BENCH_WORKER="1")
        self.name = name
        self.p = subprocess.Popen([sys.executable, __file__, "--worker", "--threads", str(threads)], env=env,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def __call__(self, **cmd) -> dict:
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        out = json.loads(self.p.stdout.readline())
        if "error" in out:
            raise RuntimeError(f"{self.name} worker: {out['error']}")
        return out

    def close(self) -> None:
        self.p.stdin.close()
        self.p.wait(timeout=60)


def _commit(package_dir: str) -> str:
    """The git commit (short, ``+dirty`` with uncommitted changes) of the tree holding a package."""
    def git(*a):
        return subprocess.run(["git", "-C", package_dir, *a], capture_output=True, text=True).stdout.strip()

    head = git("rev-parse", "--short", "HEAD") or "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def _dgcnn_section(preset: str) -> dict:
    """The preset's ``registration.bpnet`` with the DGCNN network of 1ee8098 (what this
    benchmark times: `cpu` / `quick` now train ``learned: fpfh_metric``, whose step is
    milliseconds) and its one-scale dense FPFH. A baseline tree that predates a key gets
    the section without it (``context: true`` and one scale are what it always did)."""
    from autosynth.config import load_preset

    return {**load_preset(preset)["registration"]["bpnet"], "learned": "dgcnn", "fpfh_scales": [1.0]}


def _make_pairs(preset: str, steps: int, path: str) -> None:
    """The benchmark's batches, made once with this tree's pair code (features included)."""
    import torch
    from bench_registration import BATCH_KEYS, _meshes

    from autosynth.config import load_preset
    from autosynth.registration.learned import models
    from autosynth.registration.pairs.datasets import PairDataset
    from autosynth.registration.pairs.make import PairConfig

    cfg = load_preset(preset)
    reg = cfg["registration"]
    B = int(reg["train"]["batch_size"])
    ncfg = models.net_config("bpnet", _dgcnn_section(preset))
    ds = PairDataset(_meshes(), PairConfig.from_config(reg["pairs"]), 0, features=models.dense_features_for(ncfg))
    items = [ds[i] for i in range(B * steps)]
    torch.save([{k: torch.stack([it[k] for it in items[s * B:(s + 1) * B]]) for k in BATCH_KEYS if k in items[0]}
                for s in range(steps)], path)


def _diff(a, b) -> float:
    return float((a.double() - b.double()).abs().max())


def _rel(a, b) -> float:
    return float((a.double() - b.double()).abs().max() / (b.double().abs().max() + 1e-30))


def _agreement(dumps: dict) -> dict:
    import torch

    out = {}
    for key, (x, y) in dumps.items():
        a, b = torch.load(x), torch.load(y)
        out[key] = {"loss_diff": _diff(a["loss"], b["loss"]), "output_max_diff": _diff(a["log_p"], b["log_p"]),
                    "grad_max_rel_diff": max(_rel(a["grads"][k], b["grads"][k]) for k in b["grads"]),
                    "grad_max_abs_diff": max(_diff(a["grads"][k], b["grads"][k]) for k in b["grads"])}
    return out


def _ratio(base: list[float], new: list[float]) -> dict:
    b, n = np.median(base), np.median(new)
    pairs = sorted(x / y for x, y in zip(base, new))
    return {"base_s": float(b), "new_s": float(n), "base_s_range": [float(min(base)), float(max(base))],
            "new_s_range": [float(min(new)), float(max(new))], "speedup": float(b / n),
            "speedup_range_pairwise": [float(pairs[0]), float(pairs[-1])]}


def _bpnet(args, workers: dict, t: Path, lim: dict, res: dict) -> None:
    """The BPNet part: interleaved steps, FLOPs, agreement of loss, output and gradients."""
    _make_pairs(args.bpnet_preset, args.steps + 1, str(t / "batches.pt"))
    for k, w in workers.items():
        w(op="bpnet_setup", preset=args.bpnet_preset, bpnet=_dgcnn_section(args.bpnet_preset), batches=str(t / "batches.pt"),
          weights=str(t / "w0.pt") if k == "new" else None)
    times: dict = {"base": [], "new": []}
    losses: dict = {"base": [], "new": []}
    for s in range(args.steps + 1):
        order = ("base", "new") if s % 2 == 0 else ("new", "base")
        for k in order:
            r = workers[k](op="bpnet_step")
            losses[k].append(r["loss"])
            if s:
                times[k].append(r["seconds"])
    bp = _ratio(times["base"], times["new"])
    # each tree's own count: a form may do less arithmetic for the same result
    fl = {k: workers[k](op="bpnet_flops")["flops"] for k in workers}
    bp["flops_per_step"], bp["flops_per_step_base"] = fl["new"], fl["base"]
    bp["achieved_new"] = achieved(fl["new"], bp["new_s"], lim, args.threads)
    bp["achieved_base"] = achieved(fl["base"], bp["base_s"], lim, args.threads)
    bp["loss_curve_max_diff"] = float(np.max(np.abs(np.subtract(losses["base"], losses["new"]))))
    dumps = {}
    for dt in ("float32", "float64"):
        for k in ("base", "new"):
            workers[k](op="bpnet_dump", weights=str(t / "w0.pt"), dtype=dt, out=str(t / f"{k}_{dt}.pt"))
        workers["new"](op="bpnet_dump", weights=str(t / "w0.pt"), dtype=dt, naive=True, out=str(t / f"ref_{dt}.pt"))
        dumps[f"new_vs_base_{dt}"] = (str(t / f"new_{dt}.pt"), str(t / f"base_{dt}.pt"))
        dumps[f"new_vs_reference_form_{dt}"] = (str(t / f"new_{dt}.pt"), str(t / f"ref_{dt}.pt"))
    bp["agreement"] = _agreement(dumps)
    res["bpnet"] = bp
    print(f"BPNet step ({args.bpnet_preset}): base {bp['base_s']:.3f} s, new {bp['new_s']:.3f} s, "
          f"{bp['speedup']:.2f}x (pairwise {bp['speedup_range_pairwise'][0]:.2f}-{bp['speedup_range_pairwise'][1]:.2f}); "
          f"{bp['flops_per_step'] / 1e9:.2f} GFLOP (base {bp['flops_per_step_base'] / 1e9:.2f}): new "
          f"{100 * bp['achieved_new']['fraction_of_limit']:.0f}%, base {100 * bp['achieved_base']['fraction_of_limit']:.0f}% "
          "of the matmul rate", flush=True)
    for key, a in bp["agreement"].items():
        print(f"  {key}: loss {a['loss_diff']:.1e}, output {a['output_max_diff']:.1e}, grad rel {a['grad_max_rel_diff']:.1e}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=os.environ.get("AUTOSYNTH_BASELINE_SRC"),
                    help="src/ folder of the baseline tree (e.g. a git worktree of 1ee8098); default $AUTOSYNTH_BASELINE_SRC")
    ap.add_argument("--bpnet-preset", default="cpu")
    ap.add_argument("--surrogate-preset", default="quick")
    ap.add_argument("--steps", type=int, default=8, help="timed BPNet steps per tree (after one warm-up); 0: no BPNet part")
    ap.add_argument("--iterations", type=int, default=100, help="surrogate steps per timed train_surrogate call")
    ap.add_argument("--repeats", type=int, default=3, help="timed train_surrogate calls per tree")
    ap.add_argument("--trials", type=int, default=0, help="whole surrogate trials per tree")
    ap.add_argument("--trial-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override of this tree's trial config (repeatable; the baseline's is its preset)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per worker (training uses 1 beside a pair worker)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "speed.json"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker(args.threads)
        return 0
    if not args.baseline:  # make bench runs every bench_*.py without arguments
        print("bench_speed: no baseline tree (--baseline or $AUTOSYNTH_BASELINE_SRC): nothing to compare, skipped")
        return 0
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning)
    sys.path.insert(0, str(ROOT / "src"))
    from autosynth.io import provenance, relative_paths, write_json

    lim = matmul_reference()
    print(describe(lim), flush=True)
    res: dict = {"threads": args.threads, "machine_limit": lim}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        workers = {"base": Worker("base", str(Path(args.baseline).resolve()), args.threads),
                   "new": Worker("new", str(ROOT / "src"), args.threads)}
        try:
            res["commits"] = {k: _commit(w(op="where")["autosynth"]) for k, w in workers.items()}
            if args.steps:
                _bpnet(args, workers, t, lim, res)
            # surrogate
            from autosynth import seeding
            from autosynth.config import load_preset
            from autosynth.policy import Policy
            from autosynth.synth import generate_points

            cfg = load_preset(args.surrogate_preset)
            d_syn = generate_points(Policy.from_labels(POLICY), int(cfg["fitness"]["num_shapes"]), int(cfg["surrogate"]["points"]),
                                    seeding.derive_int(0, "fitness", "dsyn"))
            np.save(t / "d_syn.npy", d_syn)
            for w in workers.values():
                w(op="surrogate_setup", preset=args.surrogate_preset, data=str(t / "d_syn.npy"))
                w(op="surrogate_train", iterations=5)  # warm-up (numba, thread pool)
            st: dict = {"base": [], "new": []}
            for r in range(args.repeats):
                for k in (("base", "new") if r % 2 == 0 else ("new", "base")):
                    st[k].append(workers[k](op="surrogate_train", iterations=args.iterations,
                                            weights=str(t / f"s_{k}.pt"))["seconds"] / args.iterations)
            import torch

            wa, wb = torch.load(t / "s_new.pt"), torch.load(t / "s_base.pt")
            su = _ratio(st["base"], st["new"])
            su["iterations"] = args.iterations
            su["weights_max_abs_diff"] = max(_diff(wa[k], wb[k]) for k in wb if wb[k].is_floating_point())
            su["weights_bitwise_equal"] = all(torch.equal(wa[k], wb[k]) for k in wb)
            fl = {k: workers[k](op="surrogate_flops")["flops"] for k in workers}
            su["flops_per_step"], su["flops_per_step_base"] = fl["new"], fl["base"]
            su["achieved_new"] = achieved(fl["new"], su["new_s"], lim, args.threads)
            su["achieved_base"] = achieved(fl["base"], su["base_s"], lim, args.threads)
            res["surrogate_step"] = su
            print(f"surrogate step ({args.surrogate_preset}): base {1e3 * su['base_s']:.1f} ms, new {1e3 * su['new_s']:.1f} ms, "
                  f"{su['speedup']:.2f}x; weights after {args.iterations} steps: max diff {su['weights_max_abs_diff']:.1e} "
                  f"(bitwise equal: {su['weights_bitwise_equal']}); new at {100 * su['achieved_new']['fraction_of_limit']:.1f}% "
                  f"of the matmul rate", flush=True)
            if args.trials:
                tr: dict = {"base": [], "new": []}
                for r in range(args.trials):
                    for k in (("base", "new") if r % 2 == 0 else ("new", "base")):
                        sets = args.trial_set if k == "new" else []
                        tr[k].append(workers[k](op="trial", preset=args.surrogate_preset, seed=0, sets=sets))
                        print(f"  trial {k}: {tr[k][-1]['seconds']:.1f} s, fitness {tr[k][-1]['fitness']!r}", flush=True)
                ratio = _ratio([x["seconds"] for x in tr["base"]], [x["seconds"] for x in tr["new"]])
                ratio["fitness"] = {k: [x["fitness"] for x in v] for k, v in tr.items()}
                ratio["fitness_max_abs_diff"] = float(np.max(np.abs(np.subtract(ratio["fitness"]["base"], ratio["fitness"]["new"]))))
                ratio["trials"] = tr
                res["surrogate_trial"] = ratio
                print(f"quick trial: base {ratio['base_s']:.1f} s, new {ratio['new_s']:.1f} s, {ratio['speedup']:.2f}x; "
                      f"fitness diff {ratio['fitness_max_abs_diff']:.2e}")
        finally:
            for w in workers.values():
                w.close()
    res["machine_limit_end"] = matmul_reference()
    print(f"at the end: {describe(res['machine_limit_end'])}")
    res["args"] = {k: v for k, v in vars(args).items() if k not in ("baseline", "out", "worker")}
    res["provenance"] = provenance(kind="benchmark", name="speed")
    write_json(args.out, relative_paths(res))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
