"""Where trials run: ``serial`` (in process), ``local`` (worker processes, the default)
or ``ray`` (Ray tasks on a cluster). A registry users may extend.

Every executor runs `execute_trial` (a top-level, picklable function) and reports one
outcome dict per task:

``ok`` (bool), ``fitness`` (finite float or None), ``result`` (the other JSON keys the
fitness function returned), ``error`` (str or None), ``seconds``, ``started``,
``finished``, ``worker`` (host:pid), ``died`` (the worker process died), ``alone``
(with ``died``: no other task was running beside it in the same pool, so this task is
the culprit).

The fitness function is named by a ``module:function`` path (``search.fitness`` in the
config), resolved inside the worker, so a user may plug in their own task network:
any top-level ``fn(policy: dict, target: str, config: dict, seed: int) -> dict`` with a
``fitness`` key (a loss: lower is better).
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime
import importlib
import json
import math
import multiprocessing as mp
import os
import platform
import signal
import time
from collections.abc import Callable, Hashable
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from ..device import available_cores
from ..errors import InputError
from ..io import dumps_json

EXECUTORS: dict[str, Callable[..., Executor]] = {}


def register_executor(name: str):
    """Decorator registering an executor factory ``(workers, ray_address) -> Executor``."""

    def deco(fn):
        EXECUTORS[name] = fn
        return fn

    return deco


def resolve_fitness(path: str) -> Callable[..., dict]:
    """Import ``module:function``; `InputError` if it cannot be found."""
    if not isinstance(path, str) or ":" not in path:
        raise InputError(f"search.fitness must be 'module:function', got {path!r}")
    mod, _, name = path.partition(":")
    try:
        module = importlib.import_module(mod)
    except ImportError as e:
        raise InputError(f"search.fitness {path!r}: cannot import module {mod!r} ({e})") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise InputError(f"search.fitness {path!r}: module {mod!r} has no function {name!r}")
    return fn


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")


def worker_name() -> str:
    return f"{platform.node()}:{os.getpid()}"


def execute_trial(fitness: str, policy: dict, target: str | None, config: dict, seed: int,
                  options: dict | None = None) -> dict[str, Any]:
    """Run one trial and turn every exception and non-finite fitness into an outcome.
    ``options`` are extra keyword arguments of the fitness function (the multi-fidelity
    schedule's ``checkpoint`` and ``resume`` paths)."""
    started, t0 = _now(), time.perf_counter()
    out: dict[str, Any] = {"ok": False, "fitness": None, "result": {}, "error": None,
                           "worker": worker_name(), "died": False, "alone": False}
    try:
        fn = resolve_fitness(fitness)
        res = fn(policy, target, config, int(seed), **(options or {}))
        if not isinstance(res, dict) or "fitness" not in res:
            raise TypeError(f"fitness function returned {type(res).__name__}, expected a dict with 'fitness'")
        value = res["fitness"]
        value = float(value) if value is not None else float("nan")
        # the journal line already holds policy, labels and seed; the config is in config.yaml
        extra = {k: v for k, v in res.items() if k not in ("fitness", "policy", "labels", "seed", "config")}
        out["result"] = json.loads(dumps_json(extra, indent=None))
        if math.isfinite(value):
            out["ok"], out["fitness"] = True, value
        else:
            out["error"] = f"fitness is not finite ({value})"
    except Exception as e:  # recorded in the journal, retried by the runner
        out["error"] = f"{type(e).__name__}: {e}"
    out["seconds"] = time.perf_counter() - t0
    out["started"], out["finished"] = started, _now()
    return out


class Executor:
    """Base: ``capacity`` tasks at once; `submit` a keyed task, `wait` for finished ones."""

    name = "base"
    capacity = 1

    def submit(self, key: Hashable, fitness: str, policy: dict, target: str | None, config: dict,
               seed: int, options: dict | None = None) -> None:
        raise NotImplementedError

    def wait(self, timeout: float | None = None) -> list[tuple[Hashable, dict]]:
        """Block until at least one task finished (or ``timeout``); return (key, outcome)."""
        raise NotImplementedError

    def in_flight(self) -> int:
        raise NotImplementedError

    def shutdown(self) -> None:
        pass


@register_executor("serial")
class SerialExecutor(Executor):
    """Runs each trial in this process when `wait` is called (one at a time)."""

    name = "serial"

    def __init__(self, workers: int = 1, ray_address: str | None = None):
        self.capacity = 1
        self._task: tuple | None = None

    def submit(self, key, fitness, policy, target, config, seed, options=None):
        if self._task is not None:
            raise RuntimeError("serial executor runs one task at a time")
        self._task = (key, (fitness, policy, target, config, seed, options))

    def wait(self, timeout=None):
        if self._task is None:
            return []
        key, args = self._task
        self._task = None
        return [(key, execute_trial(*args))]

    def in_flight(self):
        return 0 if self._task is None else 1


def _watch_parent(parent_pid: int, period_s: float = 1.0) -> None:
    """Exit this worker when the search process ``parent_pid`` is gone, so a kill -9 of the
    search leaves no orphan trial running (the forkserver would keep its children)."""
    import threading

    def gone() -> bool:
        try:  # Linux: a killed parent may linger as a zombie until reaped
            with open(f"/proc/{parent_pid}/stat") as fh:
                return fh.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
        except FileNotFoundError:
            return True
        except OSError:  # pragma: no cover - no /proc
            pass
        try:
            os.kill(parent_pid, 0)
        except (ProcessLookupError, PermissionError):
            return True
        return False

    def watch() -> None:
        while True:
            time.sleep(period_s)
            if gone():
                os._exit(1)

    threading.Thread(target=watch, name="autosynth-parent-watch", daemon=True).start()


def _init_worker(threads: int, parent_pid: int | None = None) -> None:
    # Ctrl-C goes to the whole process group: the parent stops the pool, workers ignore it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid:
        _watch_parent(parent_pid)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)


def _context():
    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


@register_executor("local")
class LocalExecutor(Executor):
    """A `ProcessPoolExecutor` of ``workers`` processes (forkserver/spawn start).

    A worker that dies breaks the pool (`BrokenProcessPool`): every task in flight is
    reported with ``died=True`` (``alone`` when it was the only one) and the pool is
    rebuilt. Each worker gets ``max(1, cores // workers)`` BLAS/OpenMP threads.
    """

    name = "local"

    def __init__(self, workers: int = 2, ray_address: str | None = None):
        if int(workers) < 1:
            raise InputError(f"--workers must be at least 1, got {workers}")
        self.capacity = int(workers)

        self.threads = max(1, available_cores() // self.capacity)
        self._pool: cf.ProcessPoolExecutor | None = None
        self._futures: dict[cf.Future, Hashable] = {}
        self.rebuilds = 0

    def _ensure_pool(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            pool = cf.ProcessPoolExecutor(max_workers=self.capacity, mp_context=_context(),
                                          initializer=_init_worker, initargs=(self.threads, os.getpid()))
            # Start every worker now. With on-demand spawning (forkserver/spawn) CPython
            # 3.11 wakes its manager thread *before* spawning the new worker, so the
            # manager does not watch that worker's death until another result arrives:
            # a crash would go unnoticed for as long as the other trials run.
            launch = getattr(pool, "_launch_processes", None)
            if callable(launch):
                launch()
            self._pool = pool
        return self._pool

    def submit(self, key, fitness, policy, target, config, seed, options=None):
        pool = self._ensure_pool()
        try:
            fut = pool.submit(execute_trial, fitness, policy, target, config, seed, options)
        except BrokenProcessPool:
            self._rebuild()
            fut = self._ensure_pool().submit(execute_trial, fitness, policy, target, config, seed, options)
        self._futures[fut] = key

    def _rebuild(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None
        self.rebuilds += 1

    def wait(self, timeout=None):
        if not self._futures:
            return []
        done, _ = cf.wait(list(self._futures), timeout=timeout, return_when=cf.FIRST_COMPLETED)
        out, broken = [], []
        for fut in done:
            key = self._futures.pop(fut)
            try:
                out.append((key, fut.result()))
            except BrokenProcessPool:
                broken.append(key)
        if broken:
            # every task still in flight died with the pool too
            for fut in list(self._futures):
                broken.append(self._futures.pop(fut))
            alone = len(broken) == 1
            for key in broken:
                out.append((key, {"ok": False, "fitness": None, "result": {}, "died": True, "alone": alone,
                                  "error": "worker process died (killed or crashed)", "worker": None,
                                  "seconds": None, "started": None, "finished": _now()}))
            self._rebuild()
        return out

    def in_flight(self):
        return len(self._futures)

    def shutdown(self):
        if self._pool is not None:
            # terminate running trials now (Ctrl-C, SIGTERM or end): their results are not
            # needed. Workers first, then the pool: a worker still starting would otherwise
            # find the pool's semaphores gone and print a traceback.
            procs = list(getattr(self._pool, "_processes", {}).values())
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._futures.clear()


#: the ``search.ray_resources`` keys: options of ``ray.remote`` for each trial task
RAY_RESOURCE_KEYS = ("num_cpus", "num_gpus", "memory", "resources")


def ray_task_options(resources: dict | None) -> dict[str, Any]:
    """``ray.remote`` options of a trial task from ``search.ray_resources`` (validated).

    Default one CPU, no GPU. ``memory`` is bytes (null: no reservation), ``resources``
    a mapping of custom resource names to amounts.
    """
    res = dict(resources or {})
    unknown = sorted(set(res) - set(RAY_RESOURCE_KEYS))
    if unknown:
        raise InputError(f"search.ray_resources: unknown key(s) {', '.join(unknown)}; valid: {', '.join(RAY_RESOURCE_KEYS)}")
    opts: dict[str, Any] = {"num_cpus": 1.0}
    for key in ("num_cpus", "num_gpus", "memory"):
        v = res.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"search.ray_resources.{key} must be a number >= 0, got {v!r}")
        opts[key] = int(v) if key == "memory" else float(v)
    custom = res.get("resources") or {}
    if not isinstance(custom, dict) or not all(
            isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0
            for k, v in custom.items()):
        raise InputError(f"search.ray_resources.resources must map resource names to amounts >= 0, got {custom!r}")
    if custom:
        opts["resources"] = {k: float(v) for k, v in custom.items()}
    return opts


@register_executor("ray")
class RayExecutor(Executor):
    """Each trial is a Ray task (no Ray-side retries: the runner retries).

    ``ray_address``: ``auto`` or ``HOST:PORT`` of an existing cluster; None starts a
    local instance with ``workers`` CPUs. If Ray is already initialised in this process
    (e.g. by a test or a notebook), that instance is used. At most ``workers`` tasks
    are in flight. ``resources`` (``search.ray_resources``) is what each task reserves:
    ``num_cpus`` (default 1), ``num_gpus``, ``memory``, custom ``resources``. A task whose
    worker dies is reported with ``died=True, alone=True`` (Ray knows which task it
    was). Requires the ``ray`` extra.
    """

    name = "ray"

    def __init__(self, workers: int = 2, ray_address: str | None = None, resources: dict | None = None):
        self.options = ray_task_options(resources)  # bad values are reported before Ray starts
        try:
            import ray
        except ImportError:
            raise InputError("--executor ray needs Ray: pip install 'autosynth[ray]'") from None
        self.ray = ray
        self.capacity = max(1, int(workers))
        self._started = False
        if not ray.is_initialized():
            if ray_address:
                try:
                    ray.init(address=ray_address, log_to_driver=False)
                except (ConnectionError, ValueError, RuntimeError) as e:
                    raise InputError(f"cannot connect to the Ray cluster at {ray_address!r}: {e}") from None
            else:
                ray.init(num_cpus=self.capacity, include_dashboard=False, log_to_driver=False)
            self._started = True
        self._remote = ray.remote(max_retries=0, **self.options)(execute_trial)
        self._refs: dict[Any, Hashable] = {}

    def submit(self, key, fitness, policy, target, config, seed, options=None):
        self._refs[self._remote.remote(fitness, policy, target, config, seed, options)] = key

    def wait(self, timeout=None):
        if not self._refs:
            return []
        ready, _ = self.ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            key = self._refs.pop(ref)
            try:
                out.append((key, self.ray.get(ref)))
            except self.ray.exceptions.RayError as e:
                died = isinstance(e, (self.ray.exceptions.WorkerCrashedError,
                                      getattr(self.ray.exceptions, "NodeDiedError", ())))
                out.append((key, {"ok": False, "fitness": None, "result": {}, "died": died, "alone": True,
                                  "error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}",
                                  "worker": None, "seconds": None, "started": None, "finished": _now()}))
        return out

    def in_flight(self):
        return len(self._refs)

    def shutdown(self):
        for ref in list(self._refs):
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - best effort on shutdown
                pass
        self._refs.clear()
        if self._started:
            self.ray.shutdown()


def make_executor(name: str, workers: int = 2, ray_address: str | None = None, **options: Any) -> Executor:
    """The executor ``name``; ``options`` go to its factory (``resources=`` for ``ray``)."""
    if name not in EXECUTORS:
        raise InputError(f"unknown executor {name!r}; valid executors: {', '.join(sorted(EXECUTORS))}")
    return EXECUTORS[name](workers=workers, ray_address=ray_address, **options)
