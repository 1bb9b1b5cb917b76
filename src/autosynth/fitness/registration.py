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
from collections.abc import Sequence
from typing import Any

import numpy as np

from .. import seeding
from ..config import config_hash
from ..device import peak_rss_mb, pick_device, torch_settings
from ..errors import InputError
from ..io import provenance
from ..paths import resolve_data_path
from ..policy import Policy
from .checkpoints import load_checkpoint, save_trial_state
from .settings import TrialSettings, registration_checkpoint_key

# ------------------------------------------------------------------------- the target's views
_VIEWS: dict[tuple, list] = {}


def target_views(s: TrialSettings, dense) -> list:
    """The ``views`` partial views of the target (`registration.pairs.make.Pair`), made by the
    training pair maker from the target mesh with ``target.seed``; cached in the process."""
    from ..registration.pairs.datasets import PairDataset
    from ..registration.pairs.meshes import load_mesh_file

    pairs, views = s.registration.pair_config, s.fitness.registration["views"]
    path = resolve_data_path(s.target_path)
    try:
        stamp = os.stat(path).st_mtime_ns
    except OSError:
        raise InputError("target object not found", path) from None
    key = (str(path), stamp, config_hash(vars(pairs)), repr(dense), views, s.target_seed)
    if key not in _VIEWS:
        try:
            mesh = load_mesh_file(path)
        except InputError as e:
            raise InputError(f"fitness.score: registration renders partial views of the target and needs a triangle "
                             f"mesh ({e}); a point-cloud target can use fitness.score: target or relative") from None
        ds = PairDataset([mesh], pairs, s.target_seed, split="fitness-target", features=dense)
        _VIEWS.clear()  # one target at a time: a search scores every trial on the same views
        _VIEWS[key] = [ds.pair(i) for i in range(views)]
    return _VIEWS[key]


def view_errors(spec, model, views: Sequence, device: str) -> np.ndarray:
    """Rotation error (deg) of ``model``'s pose on each view (180 where the pose is not finite)."""
    from ..geometry.rotations import rotation_error_deg
    from ..registration.learned.train import evaluate_pairs

    _, pred = evaluate_pairs(spec, model, list(views), device)
    gt = np.stack([v.pose for v in views])
    re = rotation_error_deg(pred[:, :3, :3], gt[:, :3, :3])
    return np.where(np.isfinite(re), re, 180.0)


def view_score(errors: np.ndarray, max_error_deg: float) -> float:
    """The score of rotation errors: mean of min(error, theta) / theta (lower is better)."""
    e = np.asarray(errors, dtype=np.float64)
    return float(np.mean(np.minimum(e, max_error_deg) / max_error_deg))


# ------------------------------------------------------------------------- one trial
def run_registration_trial(pol: Policy, s: TrialSettings, seed: int, progress=None, *,
                           score_at: Sequence[int] = (), checkpoint=None, resume=None,
                           t_start: float | None = None) -> dict[str, Any]:
    """One trial of the registration fitness (see the module doc) under the settings ``s``
    (`autosynth.fitness.settings.read_settings`); the record has the keys of
    `autosynth.fitness.run_trial`'s (``fitness``, ``fitness_at``, ``seconds_at``, ...) and
    ``registration``: R@5/10/20deg and the median rotation error on the target views after
    training and for the untrained network."""
    import torch

    t_start = time.perf_counter() if t_start is None else t_start
    r, opts, it = s.registration, s.fitness.registration, s.fitness.iterations
    device = pick_device(s.device)
    with torch_settings(device, s.threads):
        run = _RegistrationRun(pol, s, int(seed), device, progress, t_start)
        run.prepare(resume)
        run.train(score_at, checkpoint)
    fitness_at = {str(t): run.fitness(t) for t in [*run.wanted, it]}
    fitness = fitness_at[str(it)]
    if not math.isfinite(fitness):
        raise FloatingPointError("the fitness is not finite")
    run.seconds_at[str(it)] = time.perf_counter() - t_start - run.scoring
    final, theta = run.final_errors, opts["max_error_deg"]
    used = {k: s.sections.get(k) for k in ("preset", "device", "threads")}
    used.update({"synth": dict(s.sections["synth"]), "target": dict(s.sections["target"]),
                 "fitness": dict(s.fitness.raw),
                 "registration": {"net": r.net, r.net: dict(r.net_config), "pairs": vars(r.pair_config),
                                  "train": {"batch_size": r.batch_size, "lr": r.lr, "weight_decay": r.weight_decay}}})
    return {
        "fitness": fitness,
        "fitness_at": fitness_at,
        "fitness_last_at": dict(fitness_at),
        "fitness_score": "registration",
        "fitness_target": None,
        "seconds_at": run.seconds_at,
        "crn": s.fitness.crn,
        "stream_seed": run.stream,
        "resumed_from": run.start,
        "fitness_std": float(np.std(np.minimum(final, theta) / theta)),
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
        "threads": s.threads,
        "num_params": int(sum(p.numel() for p in run.model.parameters())),
        "registration": {"net": r.net, "views": opts["views"], "max_error_deg": theta,
                         "final": _recalls(final), "untrained": run.untrained},
        "target": {"path": str(s.target_path), "rotations": opts["views"], "views": opts["views"],
                   "seed": s.target_seed},
        "config": used,
        "provenance": provenance(kind="fitness_trial", fitness="registration", policy=pol.to_dict(), seed=int(seed),
                                 config_hash=s.config_hash, torch=torch.__version__),
    }


def _recalls(errors: np.ndarray) -> dict[str, float]:
    e = np.asarray(errors, dtype=np.float64)
    return {"R@5deg": float(np.mean(e < 5)), "R@10deg": float(np.mean(e < 10)), "R@20deg": float(np.mean(e < 20)),
            "rot_median_deg": float(np.median(e))}


class _RegistrationRun:
    """The state of one registration trial: network, optimizer, step, scores."""

    def __init__(self, pol: Policy, s: TrialSettings, seed: int, device: str, progress, t_start: float):
        from ..registration.learned import models

        self.pol, self.s, self.seed, self.device = pol, s, seed, device
        self.progress, self.t_start = progress, t_start
        self.stream = s.stream(seed)
        self.spec = models.get_net(s.registration.net)
        self.dense = models.dense_features_for(dict(s.registration.net_config))
        self.key = registration_checkpoint_key(pol, seed, s)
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
        self.resume = None

    def _phase(self, name: str, done: int, total: int, info: dict | None = None) -> None:
        if self.progress:
            self.progress(name, done, total, info or {})

    def prepare(self, resume) -> None:
        """The target's views, D_syn's meshes, the network (fresh or from ``resume``)."""
        import torch

        from ..registration.learned import models
        from ..registration.pairs.datasets import PairDataset
        from ..registration.pairs.meshes import normalise_mesh
        from ..synth import generate_meshes

        s, r, n = self.s, self.s.registration, self.s.fitness.num_shapes
        t0 = time.perf_counter()
        self.views = target_views(s, self.dense)  # first: a bad target fails before any long work
        self.timings["target_s"] = time.perf_counter() - t0
        self.resume = resume
        ck = load_checkpoint(resume, self.key) if resume else None
        self.start = int(ck["iteration"]) if ck else 0
        if self.start > s.fitness.iterations:
            raise InputError(f"{resume}: checkpoint at step {self.start}, beyond fitness.iterations={s.fitness.iterations}")
        t0 = time.perf_counter()
        self._phase("generate", 0, n)
        meshes = [normalise_mesh(m, what=f"policy {self.pol} shape {i}") for i, m in enumerate(
            generate_meshes(self.pol, n, seeding.derive_int(self.stream, "fitness", "dsyn"), space=s.space,
                            union=s.union))]
        self._phase("generate", n, n)
        self.timings["generate_s"] = time.perf_counter() - t0
        self.dataset = PairDataset(meshes, r.pair_config, seeding.derive_int(self.stream, "fitness", "pairs"),
                                   split="train", features=self.dense)
        self.model = models.init_weights(self.spec.build(dict(r.net_config)),
                                         seeding.derive_int(self.stream, "fitness", "init")).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=r.lr, weight_decay=r.weight_decay, foreach=True)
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
        self.scores[step] = view_score(errors, self.s.fitness.registration["max_error_deg"])
        self.scoring += time.perf_counter() - s0
        return errors

    def train(self, score_at: Sequence[int], checkpoint) -> None:
        """Steps ``start`` .. ``iterations``, scoring at the tail points and ``score_at``."""
        import torch

        fit, r = self.s.fitness, self.s.registration
        iterations, workers, views = fit.iterations, fit.registration["workers"], fit.registration["views"]
        self.wanted, needed = fit.score_plan(self.start, score_at, self.scores, self.resume)
        if self.untrained is None:
            errors = self.measure(0)
            self.untrained = {**_recalls(errors), "score": self.scores.pop(0)}
        B = r.batch_size
        loader = torch.utils.data.DataLoader(
            self.dataset, batch_size=B, sampler=range(self.start * B, iterations * B), num_workers=workers,
            persistent_workers=False, prefetch_factor=2 if workers else None,
            generator=seeding.torch_generator(self.stream, "fitness", "loader"))
        self.model.train()
        step, losses, t_loop = self.start, [], time.perf_counter()
        self._phase("train", step, iterations)
        for batch in loader:
            losses.append(self._step(batch, step))
            step += 1
            if step % 10 == 0 or step == iterations:
                self.curve.append({"iteration": step, "loss": float(np.mean(losses[-10:]))})
                self._phase("train", step, iterations, {"loss": self.curve[-1]["loss"]})
            if step in needed and step < iterations:
                self.measure(step)
                self.model.train()
                if checkpoint is not None:  # a killed trial continues from its last score
                    self._save(checkpoint, step)
            if step in self.wanted:
                self.seconds_at[str(step)] = time.perf_counter() - self.t_start - self.scoring
        loop = time.perf_counter() - t_loop
        self.iters_per_s = (step - self.start) / loop if loop > 0 and step > self.start else 0.0
        t0 = time.perf_counter()
        self.final_errors = self.measure(iterations)
        self.timings.update(train_s=loop, evaluate_s=time.perf_counter() - t0)
        self._phase("evaluate", views, views, {"fitness": self.fitness(iterations)})
        if checkpoint is not None:
            self._save(checkpoint, iterations)

    def _step(self, batch: dict, step: int) -> float:
        """One optimizer step, the training loop's (`registration.learned.train.optimizer_step`);
        nan for a skipped non-finite loss."""
        from ..registration.learned.train import optimizer_step

        loss = optimizer_step(self.spec, self.model, self.opt, batch, self.device,
                              seeding.torch_generator(self.stream, "fitness", "step", step))
        return float("nan") if loss is None else loss

    def _save(self, path, step: int) -> None:
        save_trial_state(path, key=self.key, iteration=step, model=self.model.state_dict(),
                         optimizer=self.opt.state_dict(),
                         scores={str(k): float(v) for k, v in sorted(self.scores.items())},
                         untrained=self.untrained, curve=self.curve)

    def fitness(self, t: int) -> float:
        pts = self.s.fitness.tail_points(t)
        return float(sum(self.scores[p] for p in pts) / len(pts))
