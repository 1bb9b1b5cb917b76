"""Eq. 1 of the paper as a fitness: train the preset's registration network on D_syn(P)
briefly, score how well it registers the target object (``fitness.score: registration``).

The paper scores a policy P by the registration accuracy of the network trained on
D_syn(P), measured on the target data, and replaces that by the surrogate autoencoder only
because training the network was too expensive. The `cpu` preset's learned metric trains in
minutes, so eq. 1 itself is affordable at CPU scale:

1. D_syn(P): ``fitness.num_shapes`` meshes of the policy (`synth.generate_meshes`, the shapes
   of `autosynth generate` with the same seed);
2. the network ``fitness.registration.net`` (the ``registration.<net>`` section of the preset:
   what `autosynth train` trains) trained for ``fitness.iterations`` steps on pairs of those
   meshes, exactly as `autosynth train` makes them (``registration.pairs``: partial views with
   the sensor model) and steps (``registration.train``'s batch size, learning rate and weight
   decay; batch ``s`` holds pairs ``s*B ... s*B+B-1`` of the seeded stream);
3. the score: ``fitness.registration.views`` partial views of the target object, rendered
   by the same pair maker from the target mesh with the seed ``target.seed`` (the same views
   for every trial of a search: the D_tgt of eq. 1), registered by the trained network with
   its test-time pose head; the score is the mean over views of min(rotation error,
   theta) / theta, theta = ``fitness.registration.max_error_deg`` (default 30 deg): 1 minus
   the area under the rotation-error recall curve up to theta, in [0, 1], lower is better.
   Unlike a recall at one threshold it moves with every view's error below theta, so
   close policies are still told apart.

Everything is a function of (policy, target, config, seed): same seed, device and thread
count give the same value to the last bit. ``checkpoint`` / ``resume`` hold the network, its
optimizer, the step and the scores so far, so a killed or promoted (``search.rungs``) trial
continues with the batches an uninterrupted one would have seen. ``fitness.tail`` averages
the score at the last step and every ``fitness.tail_every`` before it, as for the surrogate.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import seeding
from .config import config_hash
from .device import peak_rss_mb, pick_device
from .errors import InputError
from .io import provenance
from .paths import resolve_data_path
from .policy import Policy, SearchSpace

#: ``fitness.registration`` keys and their defaults
REGISTRATION_DEFAULTS: dict[str, Any] = {
    "net": "bpnet",         # the registration network trained (registration.<net> of the preset)
    "views": 64,            # partial views of the target scored
    "max_error_deg": 30.0,  # theta of the score: mean of min(rotation error, theta) / theta
    "workers": 0,           # DataLoader processes making training pairs (0: in the trial's process)
}

#: the fitness keys a registration trial reads besides its own section (others are the surrogate's)
USED_FITNESS_KEYS = ("num_shapes", "iterations", "tail", "tail_every", "crn", "repeats", "score", "registration")


@dataclass(frozen=True)
class RegistrationTrialConfig:
    """The validated settings of one registration-fitness trial."""

    net: str
    net_config: Mapping[str, Any]
    pair_config: Any  # registration.pairs.make.PairConfig
    num_shapes: int
    iterations: int
    batch_size: int
    lr: float
    weight_decay: float
    views: int
    max_error_deg: float
    workers: int
    tail: int
    tail_every: int
    crn: bool
    stream: int
    target_path: Any
    target_seed: int
    space: SearchSpace | None
    union: str

    def tail_points(self, t: int) -> list[int]:
        from .trial_settings import tail_points

        return tail_points(t, self.tail, self.tail_every)


def registration_options(fit: Mapping[str, Any]) -> dict[str, Any]:
    """``fitness.registration`` with its defaults, checked; `InputError` naming the key."""
    sec = fit.get("registration") or {}
    if not isinstance(sec, Mapping):
        raise InputError(f"fitness.registration must be a mapping of {', '.join(REGISTRATION_DEFAULTS)}, got {sec!r}")
    out = dict(REGISTRATION_DEFAULTS)
    for k, v in sec.items():
        if k not in out:
            raise InputError(f"fitness.registration: unknown key {k!r}; valid: {', '.join(sorted(out))}")
        out[k] = v
    if not isinstance(out["net"], str) or not out["net"]:
        raise InputError(f"fitness.registration.net must name a registration network (bpnet, idam), got {out['net']!r}")
    for key, low in (("views", 1), ("workers", 0)):
        v = out[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < low:
            raise InputError(f"fitness.registration.{key} must be an integer >= {low}, got {v!r}")
        out[key] = int(v)
    theta = out["max_error_deg"]
    if isinstance(theta, bool) or not isinstance(theta, (int, float)) or not 0.0 < float(theta) <= 180.0:
        raise InputError(f"fitness.registration.max_error_deg must be a number in (0, 180], got {theta!r}")
    out["max_error_deg"] = float(theta)
    return out


def registration_trial_config(config: Mapping[str, Any], seed: int, target=None) -> RegistrationTrialConfig:
    """The settings of a registration trial with ``seed`` under ``config``, checked."""
    from .registration.learned import models
    from .registration.learned.train import train_config
    from .registration.pairs.make import PairConfig
    from .trial_settings import _fitness_options, _pos_int, _schedule_options, _section, _stream_seed

    fit = _section(config, "fitness")
    syn = _section(config, "synth")
    tgt = _section(config, "target")
    reg = _section(config, "registration")
    opts = registration_options(fit)
    crn, ema, tail, tail_every = _fitness_options(fit)
    if ema > 0:
        raise InputError("fitness.ema averages the surrogate's weights; fitness.score: registration scores the "
                         "trained network itself: set fitness.ema: 0")
    if _schedule_options(fit)[0] != "constant":
        raise InputError("fitness.lr_schedule applies to the surrogate; fitness.score: registration trains with "
                         "registration.train's constant rate: set fitness.lr_schedule: constant")
    net = opts["net"]
    ncfg = models.net_config(net, reg.get(net))  # InputError for an unknown network or key
    tcfg = train_config(reg.get("train"))
    target_path = target or tgt.get("path")
    if not target_path:
        raise InputError("no target object given (pass one or set target.path)")
    space = SearchSpace.from_yaml(resolve_data_path(syn["space"])) if syn.get("space") else None
    return RegistrationTrialConfig(
        net=net, net_config=ncfg, pair_config=PairConfig.from_config(reg.get("pairs")),
        num_shapes=_pos_int(fit, "num_shapes", "fitness"), iterations=_pos_int(fit, "iterations", "fitness"),
        batch_size=int(tcfg["batch_size"]), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"]),
        views=opts["views"], max_error_deg=opts["max_error_deg"], workers=opts["workers"], tail=tail,
        tail_every=tail_every, crn=crn, stream=_stream_seed(config, seed, crn), target_path=target_path,
        target_seed=int(tgt.get("seed", 0) or 0), space=space, union=str(syn.get("union", "fast")))


def checkpoint_key(pol: Policy, seed: int, config: Mapping[str, Any], tc: RegistrationTrialConfig) -> str:
    """What a registration trial's checkpoint must match to be continued: everything that
    shapes its training and scoring, fitness.iterations excepted (a longer budget continues)."""
    fit = {k: v for k, v in dict(config.get("fitness") or {}).items() if k in USED_FITNESS_KEYS and k != "iterations"}
    fit["registration"] = registration_options(config.get("fitness") or {})
    sections = {"synth": config.get("synth"), "target": config.get("target"), "device": config.get("device"),
                "net_config": dict(tc.net_config), "pairs": vars(tc.pair_config),
                "train": {"batch_size": tc.batch_size, "lr": tc.lr, "weight_decay": tc.weight_decay}}
    if tc.crn:
        sections["seed"] = int(config.get("seed", 0) or 0)
    return f"registration|{pol}|{int(seed)}|" + config_hash({**sections, "fitness": fit})


# ------------------------------------------------------------------------- the target's views
_VIEWS: dict[tuple, list] = {}


def target_views(tc: RegistrationTrialConfig, dense) -> list:
    """The ``views`` partial views of the target (`registration.pairs.make.Pair`), made by the
    training pair maker from the target mesh with ``target.seed``; cached in the process."""
    from .registration.pairs.datasets import PairDataset
    from .registration.pairs.meshes import load_mesh_file

    path = resolve_data_path(tc.target_path)
    try:
        stamp = os.stat(path).st_mtime_ns
    except OSError:
        raise InputError("target object not found", path) from None
    key = (str(path), stamp, config_hash(vars(tc.pair_config)), repr(dense), tc.views, tc.target_seed)
    if key not in _VIEWS:
        try:
            mesh = load_mesh_file(path)
        except InputError as e:
            raise InputError(f"fitness.score: registration renders partial views of the target and needs a triangle "
                             f"mesh ({e}); a point-cloud target can use fitness.score: target or relative") from None
        ds = PairDataset([mesh], tc.pair_config, tc.target_seed, split="fitness-target", features=dense)
        _VIEWS.clear()  # one target at a time: a search scores every trial on the same views
        _VIEWS[key] = [ds.pair(i) for i in range(tc.views)]
    return _VIEWS[key]


def view_errors(spec, model, views: Sequence, device: str) -> np.ndarray:
    """Rotation error (deg) of ``model``'s pose on each view (180 where the pose is not finite)."""
    from .geometry.rotations import rotation_error_deg
    from .registration.learned.train import evaluate_pairs

    _, pred = evaluate_pairs(spec, model, list(views), device)
    gt = np.stack([v.pose for v in views])
    re = rotation_error_deg(pred[:, :3, :3], gt[:, :3, :3])
    return np.where(np.isfinite(re), re, 180.0)


def view_score(errors: np.ndarray, max_error_deg: float) -> float:
    """The score of rotation errors: mean of min(error, theta) / theta (lower is better)."""
    e = np.asarray(errors, dtype=np.float64)
    return float(np.mean(np.minimum(e, max_error_deg) / max_error_deg))


# ------------------------------------------------------------------------- one trial
def run_registration_trial(pol: Policy, target, config: Mapping[str, Any], seed: int, progress=None, *,
                           score_at: Sequence[int] = (), checkpoint=None, resume=None,
                           t_start: float | None = None) -> dict[str, Any]:
    """One trial of the registration fitness (see the module doc); the record has the keys
    of `autosynth.fitness.run_trial`'s (``fitness``, ``fitness_at``, ``seconds_at``, ...)
    and ``registration``: R@5/10/20deg and the median rotation error on the target views
    after training and for the untrained network."""
    import torch

    from .trial_settings import _torch_settings, trial_threads

    t_start = time.perf_counter() if t_start is None else t_start
    tc = registration_trial_config(config, seed, target)
    device = pick_device(config.get("device", "auto"))
    threads = trial_threads(config)
    with _torch_settings(device, threads):
        run = _RegistrationRun(pol, tc, config, int(seed), device, progress, t_start)
        run.prepare(resume)
        run.train(score_at, checkpoint)
    fitness_at = {str(t): run.fitness(t) for t in [*run.wanted, tc.iterations]}
    fitness = fitness_at[str(tc.iterations)]
    if not math.isfinite(fitness):
        raise FloatingPointError("the fitness is not finite")
    run.seconds_at[str(tc.iterations)] = time.perf_counter() - t_start - run.scoring
    final = run.final_errors
    used = {k: config.get(k) for k in ("preset", "device", "threads")}
    used.update({"synth": dict(config.get("synth") or {}), "target": dict(config.get("target") or {}),
                 "fitness": dict(config.get("fitness") or {}),
                 "registration": {"net": tc.net, tc.net: dict(tc.net_config), "pairs": vars(tc.pair_config),
                                  "train": {"batch_size": tc.batch_size, "lr": tc.lr, "weight_decay": tc.weight_decay}}})
    return {
        "fitness": fitness,
        "fitness_at": fitness_at,
        "fitness_last_at": dict(fitness_at),
        "fitness_score": "registration",
        "fitness_target": None,
        "seconds_at": run.seconds_at,
        "crn": tc.crn,
        "stream_seed": tc.stream,
        "resumed_from": run.start,
        "fitness_std": float(np.std(np.minimum(final, tc.max_error_deg) / tc.max_error_deg)),
        "policy": pol.to_dict(),
        "labels": str(pol),
        "seed": int(seed),
        "seconds": time.perf_counter() - t_start,
        "curve": run.curve,
        "train_fitness": None,
        "peak_rss_mb": peak_rss_mb(),
        "peak_cuda_mb": (torch.cuda.max_memory_allocated(device) / 1e6) if device.startswith("cuda") else None,
        "iters_per_s": run.iters_per_s,
        "timings": run.timings,
        "device": device,
        "threads": threads,
        "num_params": int(sum(p.numel() for p in run.model.parameters())),
        "registration": {"net": tc.net, "views": tc.views, "max_error_deg": tc.max_error_deg,
                         "final": _recalls(final), "untrained": run.untrained},
        "target": {"path": str(tc.target_path), "rotations": tc.views, "views": tc.views, "seed": tc.target_seed},
        "config": used,
        "provenance": provenance(kind="fitness_trial", fitness="registration", policy=pol.to_dict(), seed=int(seed),
                                 config_hash=config_hash(dict(config)), torch=torch.__version__),
    }


def _recalls(errors: np.ndarray) -> dict[str, float]:
    e = np.asarray(errors, dtype=np.float64)
    return {"R@5deg": float(np.mean(e < 5)), "R@10deg": float(np.mean(e < 10)), "R@20deg": float(np.mean(e < 20)),
            "rot_median_deg": float(np.median(e))}


class _RegistrationRun:
    """The state of one registration trial: network, optimizer, step, scores."""

    def __init__(self, pol: Policy, tc: RegistrationTrialConfig, config: Mapping[str, Any], seed: int, device: str,
                 progress, t_start: float):
        from .registration.learned import models

        self.pol, self.tc, self.config, self.seed, self.device = pol, tc, config, seed, device
        self.progress, self.t_start = progress, t_start
        self.spec = models.get_net(tc.net)
        self.dense = models.dense_features_for(dict(tc.net_config))
        self.key = checkpoint_key(pol, seed, config, tc)
        self.scores: dict[int, float] = {}
        self.seconds_at: dict[str, float] = {}
        self.curve: list[dict[str, float]] = []
        self.timings: dict[str, float] = {}
        self.scoring = 0.0
        self.start = 0
        self.untrained: dict[str, float] | None = None
        self.final_errors = np.zeros(0)
        self.iters_per_s = 0.0
        self.wanted: list[int] = []

    def _phase(self, name: str, done: int, total: int, info: dict | None = None) -> None:
        if self.progress:
            self.progress(name, done, total, info or {})

    def prepare(self, resume) -> None:
        """The target's views, D_syn's meshes, the network (fresh or from ``resume``)."""
        import torch

        from .registration.learned import models
        from .registration.pairs.datasets import PairDataset
        from .registration.pairs.meshes import normalise_mesh
        from .synth import generate_meshes
        from .trial_settings import load_checkpoint

        tc = self.tc
        t0 = time.perf_counter()
        self.views = target_views(tc, self.dense)  # first: a bad target fails before any long work
        self.timings["target_s"] = time.perf_counter() - t0
        ck = load_checkpoint(resume, self.key) if resume else None
        self.start = int(ck["iteration"]) if ck else 0
        if self.start > tc.iterations:
            raise InputError(f"{resume}: checkpoint at step {self.start}, beyond fitness.iterations={tc.iterations}")
        t0 = time.perf_counter()
        self._phase("generate", 0, tc.num_shapes)
        meshes = [normalise_mesh(m, what=f"policy {self.pol} shape {i}") for i, m in enumerate(
            generate_meshes(self.pol, tc.num_shapes, seeding.derive_int(tc.stream, "fitness", "dsyn"), space=tc.space,
                            union=tc.union))]
        self._phase("generate", tc.num_shapes, tc.num_shapes)
        self.timings["generate_s"] = time.perf_counter() - t0
        self.dataset = PairDataset(meshes, tc.pair_config, seeding.derive_int(tc.stream, "fitness", "pairs"),
                                   split="train", features=self.dense)
        self.model = models.init_weights(self.spec.build(dict(tc.net_config)),
                                         seeding.derive_int(tc.stream, "fitness", "init")).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay, foreach=True)
        if ck is not None:
            self.model.load_state_dict(ck["model"])
            self.opt.load_state_dict(ck["optimizer"])
            self.scores = {int(k): float(v) for k, v in (ck.get("scores") or {}).items()}
            self.untrained = ck.get("untrained")
            self.curve = list(ck.get("curve") or [])

    def measure(self, step: int) -> np.ndarray:
        """Score the network on the target's views at ``step`` (kept in ``scores``)."""
        s0 = time.perf_counter()
        errors = view_errors(self.spec, self.model, self.views, self.device)
        self.scores[step] = view_score(errors, self.tc.max_error_deg)
        self.scoring += time.perf_counter() - s0
        return errors

    def train(self, score_at: Sequence[int], checkpoint) -> None:
        """Steps ``start`` .. ``iterations``, scoring at the tail points and ``score_at``."""
        import torch

        tc = self.tc
        self.wanted = sorted({int(t) for t in score_at if self.start < int(t) < tc.iterations})
        needed = sorted({p for t in [*self.wanted, tc.iterations] for p in tc.tail_points(t)})
        missing = [p for p in needed if p <= self.start and p not in self.scores]
        if missing:
            raise InputError(f"fitness.tail needs scores at steps {missing}, before the checkpoint's step "
                             f"{self.start}, which it does not hold")
        if self.untrained is None:
            errors = self.measure(0)
            self.untrained = {**_recalls(errors), "score": self.scores.pop(0)}
        B = tc.batch_size
        loader = torch.utils.data.DataLoader(
            self.dataset, batch_size=B, sampler=range(self.start * B, tc.iterations * B), num_workers=tc.workers,
            persistent_workers=False, prefetch_factor=2 if tc.workers else None,
            generator=seeding.torch_generator(tc.stream, "fitness", "loader"))
        self.model.train()
        step, losses, t_loop = self.start, [], time.perf_counter()
        self._phase("train", step, tc.iterations)
        for batch in loader:
            losses.append(self._step(batch, step))
            step += 1
            if step % 10 == 0 or step == tc.iterations:
                self.curve.append({"iteration": step, "loss": float(np.mean(losses[-10:]))})
                self._phase("train", step, tc.iterations, {"loss": self.curve[-1]["loss"]})
            if step in needed and step < tc.iterations:
                self.measure(step)
                self.model.train()
                if checkpoint is not None:  # a killed trial continues from its last score
                    self._save(checkpoint, step)
            if step in self.wanted:
                self.seconds_at[str(step)] = time.perf_counter() - self.t_start - self.scoring
        loop = time.perf_counter() - t_loop
        self.iters_per_s = (step - self.start) / loop if loop > 0 and step > self.start else 0.0
        t0 = time.perf_counter()
        self.final_errors = self.measure(tc.iterations)
        self.timings.update(train_s=loop, evaluate_s=time.perf_counter() - t0)
        self._phase("evaluate", tc.views, tc.views, {"fitness": self.fitness(tc.iterations)})
        if checkpoint is not None:
            self._save(checkpoint, tc.iterations)

    def _step(self, batch: dict, step: int) -> float:
        """One optimizer step, the training loop's (`registration.learned.train.optimizer_step`);
        nan for a skipped non-finite loss."""
        from .registration.learned.train import optimizer_step

        loss = optimizer_step(self.spec, self.model, self.opt, batch, self.device,
                              seeding.torch_generator(self.tc.stream, "fitness", "step", step))
        return float("nan") if loss is None else loss

    def _save(self, path, step: int) -> None:
        from .checkpoint_io import write_checkpoint
        from .trial_settings import CHECKPOINT_FORMAT

        write_checkpoint(path, {"format": CHECKPOINT_FORMAT, "key": self.key, "iteration": int(step),
                                "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                                "scores": {str(k): float(v) for k, v in sorted(self.scores.items())},
                                "untrained": self.untrained, "curve": self.curve})

    def fitness(self, t: int) -> float:
        pts = self.tc.tail_points(t)
        return float(sum(self.scores[p] for p in pts) / len(pts))
