"""A cheap, deterministic fitness with the same signature as `autosynth.fitness.run_trial`.

For tests, benchmarks and trying the search machinery without training a network:
``--set search.fitness=tests.support.toy:fitness`` (with the repository root on the Python path;
the test suite and the benchmarks put it there). The value is closed form,

    fitness(labels) = sum_i (labels_i - optimum_i) ** 2     (0 at the optimum)

plus optional seeded noise, but every call also does real CPU work (``work`` chained
SHA-256 rounds, about 1e6 per second on one core) so trials take time, use a core and
can be killed half-way. Faults can be injected for tests: ``fault`` is ``raise``,
``nan`` or ``kill`` (the process kills itself with SIGKILL) and ``fault_rate`` the
fraction of (policy, seed) pairs affected, chosen by hash (so a retry with another
seed may succeed). Settings come from the config's ``search.toy`` section.

Fidelity (for the multi-fidelity schedule): with ``fidelity`` > 0 the value also holds
``fidelity * u(labels) / sqrt(fitness.iterations)``, a per-policy bias in [0, fidelity)
that fades with the training budget, so short and long "trainings" rank policies
differently. ``checkpoint=`` writes a small JSON state (labels, seed, iterations) and
``resume=`` continues from one (it must be of the same labels and seed and of fewer
iterations; ``resumed_from`` in the result says from where), as the surrogate's
checkpoints do.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from autosynth import seeding
from autosynth.search.evolution import DEFAULT_OPS

DEFAULT_OPTIMUM = (3, 1, 4, 1, 5, 0, 2, 6, 5, 3, 5)


def labels_of(policy: Any, ops: Sequence[str] = DEFAULT_OPS) -> tuple[int, ...]:
    """Label vector of a policy given as a dict (op -> label), a sequence, or a `Policy`."""
    if hasattr(policy, "labels"):
        return tuple(int(v) for v in policy.labels)
    if isinstance(policy, dict):
        return tuple(int(policy[o]) for o in ops)
    return tuple(int(v) for v in policy)


def closed_form(labels: Sequence[int], optimum: Sequence[int] = DEFAULT_OPTIMUM) -> float:
    """Squared label distance to ``optimum`` (the toy loss, >= 0, 0 only at the optimum)."""
    a = np.asarray(labels, dtype=np.int64)
    b = np.asarray(optimum, dtype=np.int64)
    if a.shape != b.shape:
        raise ValueError(f"labels {a.shape} and optimum {b.shape} differ in length")
    return float(((a - b) ** 2).sum())


def busy_work(rounds: int, key: bytes) -> str:
    """``rounds`` chained SHA-256 hashes of ``key`` (real, unskippable CPU work)."""
    h = key
    for _ in range(int(rounds)):
        h = hashlib.sha256(h).digest()
    return h.hex()


def _fault_hit(labels: Sequence[int], seed: int, rate: float) -> bool:
    if rate <= 0:
        return False
    key = f"{list(labels)}:{seed}".encode()
    u = int.from_bytes(hashlib.sha256(key).digest()[:8], "big") / 2.0**64
    return u < rate


def _bias(labels: Sequence[int]) -> float:
    """A per-policy number in [0, 1) (hash of the labels)."""
    return int.from_bytes(hashlib.sha256(f"bias:{list(labels)}".encode()).digest()[:8], "big") / 2.0**64


def fitness(policy: Any, target: str | None, config: dict[str, Any], seed: int,
            checkpoint: str | os.PathLike | None = None,
            resume: str | os.PathLike | None = None) -> dict[str, Any]:
    """Toy trial: same signature and result keys (``fitness``, ``policy``, ``seed``,
    ``seconds``) as `autosynth.fitness.run_trial`. ``target`` is ignored."""
    t0 = time.perf_counter()
    toy = dict((config.get("search") or {}).get("toy") or {})
    labels = labels_of(policy)
    iterations = int((config.get("fitness") or {}).get("iterations") or 1)
    start = 0
    if resume is not None:
        try:
            state = json.loads(open(resume).read())
        except (OSError, ValueError) as e:
            raise ValueError(f"{resume}: cannot read toy checkpoint ({e})") from None
        if state.get("labels") != list(labels) or state.get("seed") != int(seed):
            raise ValueError(f"{resume}: checkpoint of another policy or seed")
        start = int(state["iterations"])
        if start > iterations:
            raise ValueError(f"{resume}: checkpoint at {start} iterations, beyond {iterations}")
    optimum = toy.get("optimum") or DEFAULT_OPTIMUM
    fault = toy.get("fault") or "none"
    hit = fault != "none" and _fault_hit(labels, int(seed), float(toy.get("fault_rate", 0.0)))
    work = int(toy.get("work", 0))
    half = work // 2
    digest = busy_work(half, f"{labels}:{seed}".encode())
    if hit:
        if fault == "raise":
            raise RuntimeError(f"toy fault injected for labels {list(labels)} seed {seed}")
        if fault == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
    digest = busy_work(work - half, bytes.fromhex(digest) if digest else b"")
    value = closed_form(labels, optimum)
    noise = float(toy.get("noise", 0.0))
    if noise > 0:
        value += float(seeding.rng(int(seed), "toy-noise").normal(0.0, noise))
    fid = float(toy.get("fidelity", 0.0) or 0.0)
    if fid > 0:
        value += fid * _bias(labels) / math.sqrt(iterations)
    if hit and fault == "nan":
        value = float("nan")
    if checkpoint is not None:
        tmp = f"{checkpoint}.tmp{os.getpid()}"
        with open(tmp, "w") as fh:
            fh.write(json.dumps({"labels": list(labels), "seed": int(seed), "iterations": iterations}))
        os.replace(tmp, checkpoint)
    return {
        "resumed_from": start,
        "fitness": value,
        "policy": dict(zip(DEFAULT_OPS, labels)),
        "seed": int(seed),
        "seconds": time.perf_counter() - t0,
        "digest": digest[:16],
    }
