"""The fitness of a policy: train the surrogate on D_syn(P), score it on D_tgt.

One trial (`run_trial`) generates D_syn(P) with a seed derived from the trial seed,
trains a freshly initialised surrogate autoencoder on it with Adam (batches drawn with
another derived seed), and returns the mean symmetric Chamfer distance of its
reconstructions of the target dataset D_tgt, times 1e3 (the paper's tables). Lower is
better. Everything is a function of (policy, target, config, seed): same seed, same
device and same thread count give the same fitness to the last bit.

Threads: ``config["threads"]`` > 0 is used as given; 0 means automatic: all cores of the
process's CPU set, divided by ``$AUTOSYNTH_PARALLEL_TRIALS`` when an executor runs that
many trials side by side, and 1 inside a `multiprocessing` worker process unless that
variable says otherwise.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from . import seeding
from .device import peak_rss_mb  # noqa: F401  (re-exported: part of this module's API)
from .errors import InputError

#: progress callback: (phase, done, total, info) with phase in generate/train/evaluate
Progress = Callable[[str, int, int, dict], None]

SCALE = 1e3  # Chamfer is reported x 10^3


def _section(config: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    sec = config.get(name)
    if not isinstance(sec, Mapping):
        raise InputError(f"config has no {name!r} section (is it a preset of this version?)")
    return sec


def _pos_int(sec: Mapping[str, Any], key: str, where: str, minimum: int = 1) -> int:
    try:
        v = int(sec[key])
    except KeyError:
        raise InputError(f"config lacks {where}.{key}") from None
    except (TypeError, ValueError):
        raise InputError(f"{where}.{key} must be an integer, got {sec[key]!r}") from None
    if v < minimum:
        raise InputError(f"{where}.{key} must be >= {minimum}, got {v}")
    return v


def trial_threads(config: Mapping[str, Any]) -> int:
    """Torch threads a trial should use under ``config`` in this process (see module doc)."""
    want = config.get("threads", 0) or 0
    try:
        want = int(want)
    except (TypeError, ValueError):
        raise InputError(f"threads must be an integer (0 = automatic), got {want!r}") from None
    if want < 0:
        raise InputError(f"threads must be >= 0, got {want}")
    if want > 0:
        return want
    from .device import available_cores

    cores = available_cores()
    env = os.environ.get("AUTOSYNTH_PARALLEL_TRIALS", "")
    if env.strip():
        try:
            side_by_side = max(1, int(env))
        except ValueError:
            raise InputError(f"AUTOSYNTH_PARALLEL_TRIALS must be an integer, got {env!r}") from None
        return max(1, cores // side_by_side)
    if multiprocessing.parent_process() is not None:
        return 1
    return max(1, cores)


# ----------------------------------------------------------------------------- training
def train_surrogate(model, data: np.ndarray, *, iterations: int, batch_size: int, lr: float, seed: int,
                    device: str = "cpu", log_every: int = 25, progress: Progress | None = None,
                    score_at: Sequence[int] = (), on_score: Callable[[int, Any], None] | None = None,
                    start_iteration: int = 0, optimizer_state: Mapping[str, Any] | None = None,
                    keep_optimizer: bool = False, averaged=None, ema: float = 0.0) -> dict[str, Any]:
    """Train ``model`` in place on ``data`` (N, P, 3) float32 with Adam and Chamfer loss.

    Batches are drawn epoch by epoch from a permutation stream ``seeding.rng(seed,
    "batches")`` (without replacement within an epoch). Returns ``curve`` (list of
    ``{"iteration", "train_chamfer"}``, the mean batch loss x1e3 over each window of
    ``log_every`` iterations), ``seconds``, ``iters_per_s`` and ``final_loss`` (x1e3).

    The learning rate is constant and the batch of iteration t depends only on ``seed``
    and t, so iteration t of a long run is the same computation as the last iteration of
    a t-iteration run. ``on_score(t, model)`` is called after iteration t for every t in
    ``score_at`` (the model is put back into training mode afterwards; scoring in eval
    mode under ``no_grad`` changes neither the weights nor the BatchNorm statistics).

    Continuation: ``start_iteration`` > 0 with the ``optimizer_state`` saved after that
    many iterations (``keep_optimizer=True`` returns it as ``optimizer_state``) and the
    model holding the weights of then continues the run to ``iterations``: the batch
    stream is replayed up to ``start_iteration`` without computing anything, so the
    continued run is the same computation as one uninterrupted run.

    Weight averaging: ``averaged`` (a module of the same architecture) with ``ema`` in
    (0, 1) is updated after every step t to the exponential moving average of the
    weights and BatchNorm statistics, with decay ``min(ema, 1 - 1/t)`` (a plain running
    mean until the horizon 1/(1-ema) is reached, so the initial weights do not linger).
    It must hold the average of iteration ``start_iteration`` (the model's weights when
    starting from 0). The average of iteration t is a function of the seed and t only.
    """
    import torch

    from .nn.chamfer import chamfer

    data = np.asarray(data)
    if data.ndim != 3 or data.shape[2] != 3 or len(data) == 0:
        raise InputError(f"training data must be (N, P, 3) with N > 0, got shape {data.shape}")
    if not np.isfinite(data).all():
        raise InputError("training data holds NaN or infinite coordinates")
    n = len(data)
    bs = int(batch_size)
    x_all = torch.from_numpy(np.array(data, dtype=np.float32)).to(device)
    # foreach: one multi-tensor update per step instead of a dozen small ops per parameter
    opt = torch.optim.Adam(model.parameters(), lr=float(lr), foreach=True)
    start = int(start_iteration)
    if start < 0 or start > int(iterations):
        raise InputError(f"start_iteration must be in [0, iterations={iterations}], got {start}")
    if start and optimizer_state is None:
        raise InputError("continuing a run (start_iteration > 0) needs its optimizer_state")
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    scores = {int(t) for t in score_at}
    rng = seeding.rng(seed, "batches")
    order = np.empty(0, dtype=np.int64)
    # replay the batch stream of the iterations already done (index draws only)
    for _ in range(start):
        while len(order) < bs:
            order = np.concatenate([order, rng.permutation(n)])
        order = order[bs:]
    decay = float(ema)
    if averaged is not None and not 0.0 < decay < 1.0:
        raise InputError(f"fitness.ema must be in (0, 1) when averaging weights, got {ema}")
    if averaged is not None:
        live = list(model.parameters()) + [b for b in model.buffers() if b.is_floating_point()]
        avg = list(averaged.parameters()) + [b for b in averaged.buffers() if b.is_floating_point()]
        live_int = [b for b in model.buffers() if not b.is_floating_point()]
        avg_int = [b for b in averaged.buffers() if not b.is_floating_point()]
        if len(live) != len(avg) or any(a.shape != b.shape for a, b in zip(live, avg)):
            raise InputError("the averaged model does not match the trained one")
    model.train()
    curve: list[dict[str, float]] = []
    window: list[float] = []
    t0 = time.perf_counter()
    for it in range(start + 1, int(iterations) + 1):
        while len(order) < bs:
            order = np.concatenate([order, rng.permutation(n)])
        take, order = order[:bs], order[bs:]
        batch = x_all[torch.from_numpy(take).to(device)]
        loss = chamfer(model(batch), batch).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if averaged is not None:
            with torch.no_grad():
                torch._foreach_lerp_(avg, [x.detach() for x in live], 1.0 - min(decay, 1.0 - 1.0 / it))
                for a, b in zip(avg_int, live_int):
                    a.copy_(b)
        window.append(float(loss.detach()))
        if it % log_every == 0 or it == iterations:
            value = float(np.mean(window)) * SCALE
            curve.append({"iteration": it, "train_chamfer": value})
            window = []
            if not math.isfinite(value):
                raise FloatingPointError(f"training diverged at iteration {it} (loss {value})")
            if progress:
                progress("train", it, int(iterations), {"train_chamfer": value})
        if on_score is not None and it in scores:
            on_score(it, model)
            model.train()
    seconds = time.perf_counter() - t0
    done = int(iterations) - start
    out = {
        "curve": curve,
        "seconds": seconds,
        "iters_per_s": done / seconds if seconds > 0 else float("inf"),
        "final_loss": curve[-1]["train_chamfer"] if curve else float("nan"),
    }
    if keep_optimizer:
        out["optimizer_state"] = opt.state_dict()
    return out


def evaluate_chamfer(model, data: np.ndarray, batch_size: int = 25, device: str = "cpu") -> np.ndarray:
    """Per-cloud Chamfer (not scaled) of the model's reconstructions of ``data`` (R, P, 3) -> (R,)."""
    import torch

    from .nn.chamfer import chamfer

    model.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(data), int(batch_size)):
            x = torch.from_numpy(np.array(data[s:s + int(batch_size)], dtype=np.float32)).to(device)
            out.append(chamfer(model(x), x).double().cpu().numpy())
    return np.concatenate(out)


# ----------------------------------------------------------------------------- one trial
def fit_tail(config: Mapping[str, Any]) -> int:
    try:
        return int(dict(config.get("fitness") or {}).get("tail", 1))
    except (TypeError, ValueError):
        return 0


def _checkpoint_key(pol, seed: int, config: Mapping[str, Any]) -> str:
    """What a checkpoint must match to be continued: everything but fitness.iterations."""
    from .config import config_hash

    # crn / ema at their defaults (off) are left out: checkpoints of earlier versions still match
    fit = {k: v for k, v in dict(config.get("fitness") or {}).items()
           if k != "iterations" and not (k in ("crn", "ema") and not v)
           and not (k == "tail" and v == 1) and not (k == "tail_every" and fit_tail(config) == 1)}
    sections = {k: config.get(k) for k in ("synth", "target", "surrogate", "device")}
    if fit.get("crn"):  # the search's seed drives the trial's streams
        sections["seed"] = int(config.get("seed", 0) or 0)
    return f"{pol}|{int(seed)}|" + config_hash({**sections, "fitness": fit})


def save_checkpoint(path, *, key: str, iteration: int, model, optimizer_state, d_syn: np.ndarray,
                    ema: Mapping[str, Any] | None = None, scores: Mapping[str, float] | None = None) -> None:
    """Write a trial's training state (atomically: a temporary file renamed into place);
    ``ema``: the state of the weight average (fitness.ema > 0), else not stored."""
    import torch

    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    state = {"format": "autosynth-fitness-checkpoint-1", "key": key, "iteration": int(iteration),
             "model": model.state_dict(), "optimizer": optimizer_state,
             "d_syn": torch.from_numpy(np.ascontiguousarray(d_syn))}  # a tensor: loadable with weights_only
    if ema is not None:
        state["ema"] = ema
    if scores is not None:  # fitness.tail: D_tgt scores so far, {iteration: score}
        state["scores"] = dict(scores)
    torch.save(state, tmp)
    os.replace(tmp, path)


def _legacy_array_globals() -> list:
    """What unpickling a plain float NumPy array needs (``_reconstruct``, ``ndarray``, the
    float dtypes): allowed in `load_checkpoint` for checkpoints written before D_syn was a tensor."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core.multiarray import _reconstruct
    dtypes = [getattr(np.dtypes, n) for n in ("Float32DType", "Float64DType") if hasattr(np, "dtypes")]
    return [_reconstruct, np.ndarray, np.dtype, *dtypes]


def load_checkpoint(path, key: str) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint`; InputError naming the file if it
    is unreadable or belongs to another (policy, seed, config).

    Loaded with ``weights_only=True`` (tensors and plain containers only): a checkpoint
    may come from someone else's run folder, and a pickle that names any other callable
    is refused before anything in it runs."""
    import pickle

    import torch

    path = os.fspath(path)
    try:
        # checkpoints of earlier versions hold D_syn as a NumPy float array: its reconstruction
        # (no code of the file's choosing) is allowed; anything else that is not a tensor is not
        with torch.serialization.safe_globals(_legacy_array_globals()):
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: checkpoint not found") from None
    except Exception as e:  # noqa: BLE001 - any unreadable file is bad input
        text = str(e)
        if isinstance(e, pickle.UnpicklingError) and "unsupported global" in text.lower():
            # torch's text advises weights_only=False, i.e. running the file's code: not our advice
            raise InputError(f"{path}: refused: the file contains objects other than tensors (unsafe to load)") from None
        if "WeightsUnpickler error:" in text:
            text = text.split("WeightsUnpickler error:", 1)[1].strip()
        msg = text.splitlines()[0].strip()[:200] if text.strip() else ""
        raise InputError(f"{path}: not a readable fitness checkpoint ({type(e).__name__}: {msg})") from None
    if not isinstance(ck, dict) or ck.get("format") != "autosynth-fitness-checkpoint-1":
        raise InputError(f"{path}: not a fitness checkpoint")
    if ck.get("key") != key:
        raise InputError(f"{path}: checkpoint of another policy, seed or config "
                         f"({ck.get('key')!r}, expected {key!r})")
    return ck


def run_trial(policy, target, config: Mapping[str, Any], seed: int,
              progress: Progress | None = None, *, score_at: Sequence[int] = (),
              checkpoint=None, resume=None) -> dict[str, Any]:
    """Fitness of ``policy`` on ``target``: train the surrogate on D_syn(policy), score on D_tgt.

    Args:
        policy: a `autosynth.policy.Policy`, a ``{op: label}`` dict or a label string.
        target: path of the target object (``data:`` paths allowed); None or "" uses
            ``config["target"]["path"]``.
        config: a loaded preset (sections ``synth``, ``target``, ``surrogate``, ``fitness``;
            top-level ``device`` and ``threads``).
        seed: trial seed (>= 0); D_syn, initialisation and batches use seeds derived from it,
            or, with ``fitness.crn: true`` (common random numbers), from the search's
            ``config["seed"]``: then every trial of a search shares them, and the trial
            seed changes nothing (a re-evaluation repeats the same value).
        progress: optional callback ``(phase, done, total, info)``.
        score_at: iterations (< fitness.iterations) at which D_tgt is also scored on the
            way; ``fitness_at`` maps each of them and the last iteration to its fitness.
            The fitness at t read from a longer run equals a t-iteration trial's fitness
            to the last bit (constant learning rate, batch of iteration t fixed by the
            seed): one long run gives the whole learning curve of the fitness.
        checkpoint: optional path; the training state after the last iteration (weights,
            Adam state, D_syn) is written there.
        resume: optional path of a checkpoint of the same (policy, seed, config) at fewer
            iterations; training continues from it instead of starting over, and the
            fitness equals that of an uninterrupted trial. ``seconds`` then counts only
            the continuation, and ``resumed_from`` gives the checkpoint's iteration.
            ``seconds_at`` gives, for each key of ``fitness_at``, the seconds a trial
            stopping there would have taken (scoring on the way excluded).

    Returns:
        A JSON-ready dict: ``fitness`` (mean Chamfer on D_tgt x1e3), ``fitness_std``,
        ``policy`` ({op: label}), ``labels``, ``seed``, ``seconds``, ``curve``,
        ``train_fitness`` (Chamfer x1e3 on D_syn shapes), ``peak_rss_mb``, ``iters_per_s``,
        ``timings``, ``device``, ``threads``, ``num_params``, ``target``, ``config`` (the
        sections used) and ``provenance``; ``fitness_last_at`` (the last weights' scores:
        ``fitness_at`` unless ``fitness.ema`` > 0), ``crn`` and ``stream_seed`` (the seed
        D_syn, initialisation and batches were drawn from).

    ``fitness.ema`` > 0 scores an exponential moving average of the weights (decay
    ``ema``, see `train_surrogate`) instead of the last weights. ``fitness.tail`` = n > 1
    makes the fitness the mean of n D_tgt scores, at the last iteration and at every
    ``fitness.tail_every`` iterations before it, none in the first half of the trial
    (fewer in a short trial); the scoring adds up to n - 1 evaluations of D_tgt, and
    ``fitness_at[t]`` is that mean ending at t, a t-iteration trial's fitness.
    """
    import torch

    from .config import config_hash
    from .device import pick_device, set_threads
    from .io import provenance
    from .nn.surrogate import SurrogateAE, SurrogateSpec, count_parameters, init_parameters
    from .paths import resolve_data_path
    from .policy import SearchSpace, as_policy
    from .synth import generate_points
    from .target import make_target

    t_start = time.perf_counter()
    pol = as_policy(policy)
    seed = int(seed)
    if seed < 0:
        raise InputError(f"trial seed must be >= 0, got {seed}")
    syn = _section(config, "synth")
    tgt = _section(config, "target")
    fit = _section(config, "fitness")
    spec = SurrogateSpec.from_config(_section(config, "surrogate"))
    num_shapes = _pos_int(fit, "num_shapes", "fitness")
    iterations = _pos_int(fit, "iterations", "fitness")
    batch_size = _pos_int(fit, "batch_size", "fitness")
    log_every = _pos_int(fit, "log_every", "fitness") if "log_every" in fit else 25
    eval_batch = _pos_int(fit, "eval_batch", "fitness") if "eval_batch" in fit else 25
    train_eval = _pos_int(fit, "train_eval_shapes", "fitness", 0) if "train_eval_shapes" in fit else 0
    crn = fit.get("crn", False)
    if not isinstance(crn, bool):
        raise InputError(f"fitness.crn must be true or false, got {crn!r}")
    try:
        ema = float(fit.get("ema", 0.0) or 0.0)
    except (TypeError, ValueError):
        raise InputError(f"fitness.ema must be a number in [0, 1), got {fit.get('ema')!r}") from None
    if not 0.0 <= ema < 1.0:
        raise InputError(f"fitness.ema must be in [0, 1) (0 = score the last weights), got {ema}")
    tail = _pos_int(fit, "tail", "fitness") if "tail" in fit else 1
    tail_every = _pos_int(fit, "tail_every", "fitness") if "tail_every" in fit else 100

    def tail_points(t: int) -> list[int]:
        """The iterations whose scores a t-iteration trial's fitness averages: t and up to
        tail - 1 more every tail_every before it, none in the first half of the trial (a
        short trial, e.g. a multi-fidelity rung, averages fewer)."""
        return [t - j * tail_every for j in range(tail) if 2 * (t - j * tail_every) >= t]
    # common random numbers: every trial of a search draws D_syn's shapes, the initial
    # weights and the batch order from the search's seed, not from its own trial seed
    if crn:
        try:
            stream = int(config.get("seed", 0) or 0)
        except (TypeError, ValueError):
            raise InputError(f"seed must be an integer, got {config.get('seed')!r}") from None
        if stream < 0:
            raise InputError(f"seed must be >= 0, got {stream}")
    else:
        stream = seed
    try:
        lr = float(fit["lr"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"fitness.lr must be a number, got {fit.get('lr')!r}") from None
    if not lr > 0:
        raise InputError(f"fitness.lr must be > 0, got {lr}")
    target_path = target or tgt.get("path")
    if not target_path:
        raise InputError("no target object given (pass one or set target.path)")
    rotations = _pos_int(tgt, "rotations", "target")
    tpoints = _pos_int(tgt, "points", "target")
    tseed = int(tgt.get("seed", 0) or 0)
    space = SearchSpace.from_yaml(resolve_data_path(syn["space"])) if syn.get("space") else None

    device = pick_device(config.get("device", "auto"))
    threads = trial_threads(config)
    old_threads = torch.get_num_threads()
    set_threads(threads)
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    if device.startswith("cuda"):
        # index_add_/scatter_add_ use atomics on CUDA unless deterministic mode is on
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.cuda.reset_peak_memory_stats(device)
    try:
        # the target first: a bad target file fails before any long work
        t0 = time.perf_counter()
        d_tgt = make_target(target_path, rotations, tpoints, tseed)
        t_target = time.perf_counter() - t0
        key = _checkpoint_key(pol, seed, config)
        ck = load_checkpoint(resume, key) if resume else None
        start = int(ck["iteration"]) if ck else 0
        if start > iterations:
            raise InputError(f"{resume}: checkpoint at iteration {start}, beyond fitness.iterations={iterations}")
        model = SurrogateAE(spec)
        if ck is None:
            if progress:
                progress("generate", 0, num_shapes, {})
            t0 = time.perf_counter()
            d_syn = generate_points(pol, num_shapes, spec.points, seeding.derive_int(stream, "fitness", "dsyn"),
                                    workers=int(syn.get("workers", 1) or 1), space=space,
                                    union=str(syn.get("union", "fast")))
            t_gen = time.perf_counter() - t0
            if progress:
                progress("generate", num_shapes, num_shapes, {})
            init_parameters(model, seeding.torch_generator(stream, "fitness", "init"))
        else:
            d_syn, t_gen = np.asarray(ck["d_syn"]), 0.0
            model.load_state_dict(ck["model"])
        averaged = None
        if ema > 0:
            import copy

            averaged = copy.deepcopy(model)
            if ck is not None:
                if ck.get("ema") is None:
                    raise InputError(f"{resume}: checkpoint holds no weight average (fitness.ema)")
                averaged.load_state_dict(ck["ema"])
            averaged.to(device)
        model.to(device)
        last_at: dict[str, float] = {}
        seconds_at: dict[str, float] = {}
        scoring = [0.0]  # seconds spent scoring on the way (not part of a shorter trial)
        # scores of the scored model (the average with fitness.ema) at each scored iteration;
        # a resumed trial gets those of the run it continues (a tail may reach back into it)
        scores: dict[int, float] = {int(k): float(v) for k, v in ((ck or {}).get("scores") or {}).items()}
        wanted = sorted({int(t) for t in score_at if start < int(t) < iterations})
        needed = sorted({p for t in [*wanted, iterations] for p in tail_points(t)})
        missing = [p for p in needed if p <= start and p not in scores]
        if missing:
            raise InputError(f"{resume}: fitness.tail needs D_tgt scores at iterations {missing}, before the "
                             f"checkpoint's iteration {start}, which it does not hold")
        reported = set(wanted)

        def score(it: int, m) -> None:
            s0 = time.perf_counter()
            last = float((evaluate_chamfer(m, d_tgt, eval_batch, device) * SCALE).mean())
            scores[it] = (float((evaluate_chamfer(averaged, d_tgt, eval_batch, device) * SCALE).mean())
                          if averaged is not None else last)
            s1 = time.perf_counter()
            if it in reported:
                last_at[str(it)] = last
                # what an `it`-iteration trial would have taken (without train_fitness)
                seconds_at[str(it)] = s1 - t_start - scoring[0]
            scoring[0] += s1 - s0

        tr = train_surrogate(model, d_syn, iterations=iterations, batch_size=batch_size, lr=lr,
                             seed=seeding.derive_int(stream, "fitness", "train"), device=device,
                             log_every=log_every, progress=progress,
                             score_at=[p for p in needed if start < p < iterations], on_score=score,
                             start_iteration=start, optimizer_state=ck["optimizer"] if ck else None,
                             keep_optimizer=checkpoint is not None, averaged=averaged, ema=ema)
        t0 = time.perf_counter()
        scored = averaged if averaged is not None else model
        per_rot = evaluate_chamfer(scored, d_tgt, eval_batch, device) * SCALE
        scores[iterations] = float(per_rot.mean())
        last_at[str(iterations)] = (float((evaluate_chamfer(model, d_tgt, eval_batch, device) * SCALE).mean())
                                    if averaged is not None else scores[iterations])
        if checkpoint is not None:
            save_checkpoint(checkpoint, key=key, iteration=iterations, model=model,
                            optimizer_state=tr["optimizer_state"], d_syn=d_syn,
                            ema=averaged.state_dict() if averaged is not None else None,
                            scores={str(k): v for k, v in sorted(scores.items())} if tail > 1 else None)
        train_fit = (float(evaluate_chamfer(scored, d_syn[:train_eval], eval_batch, device).mean() * SCALE)
                     if train_eval else None)
        t_eval = time.perf_counter() - t0
        if progress:
            pts = tail_points(iterations)  # the fitness (tail mean), not only the last score
            progress("evaluate", len(d_tgt), len(d_tgt), {"fitness": float(sum(scores[p] for p in pts) / len(pts))})
        peak_cuda = (torch.cuda.max_memory_allocated(device) / 1e6) if device.startswith("cuda") else None
        n_params = count_parameters(model)
    finally:
        set_threads(old_threads)
        if device.startswith("cuda"):
            torch.use_deterministic_algorithms(prev_det, warn_only=prev_warn)

    used = {k: config.get(k) for k in ("preset", "device", "threads")}
    used.update({"synth": dict(syn), "target": dict(tgt), "surrogate": spec.to_dict(), "fitness": dict(fit)})
    # the fitness at t: the mean of the scores at the tail points of t (t itself when tail = 1)
    fitness_at = {str(t): float(sum(scores[p] for p in tail_points(t)) / len(tail_points(t)))
                  for t in [*wanted, iterations]}
    fitness = fitness_at[str(iterations)]
    if not math.isfinite(fitness):
        raise FloatingPointError("the fitness is not finite (training diverged)")
    seconds_at[str(iterations)] = time.perf_counter() - t_start - scoring[0]
    return {
        "fitness": fitness,
        "fitness_at": fitness_at,
        "fitness_last_at": last_at,
        "seconds_at": seconds_at,
        "crn": crn,
        "stream_seed": stream,
        "resumed_from": start,
        "fitness_std": float(per_rot.std()),
        "policy": pol.to_dict(),
        "labels": str(pol),
        "seed": seed,
        "seconds": time.perf_counter() - t_start,
        "curve": tr["curve"],
        "train_fitness": train_fit,
        "peak_rss_mb": peak_rss_mb(),
        "peak_cuda_mb": peak_cuda,
        "iters_per_s": tr["iters_per_s"],
        "timings": {"target_s": t_target, "generate_s": t_gen, "train_s": tr["seconds"], "evaluate_s": t_eval},
        "device": device,
        "threads": threads,
        "num_params": n_params,
        "target": {"path": str(target_path), "rotations": rotations, "points": tpoints, "seed": tseed},
        "config": used,
        "provenance": provenance(kind="fitness_trial", policy=pol.to_dict(), seed=seed,
                                 config_hash=config_hash(dict(config)), torch=torch.__version__),
    }
