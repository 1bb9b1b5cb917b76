"""Evaluate registration methods on a BOP split: run them, score them, write the report folder.

``evaluate(methods, root, dataset, split, out, max_instances, config)`` runs every
method (``icp``, ``fgr``, ``ransac``, ``bpnet:CKPT``, ``idam:CKPT``, any registered name,
or ``file:POSES.csv`` for a BOP'19 results CSV made by any tool) on every target
instance: source = points sampled on the model (metres, model frame), target = the
observed cloud (metres, camera frame); the estimate is T_cam_from_model.

Three steps, one module each: running (`autosynth.eval.estimates`), scoring
(`autosynth.eval.score`: BOP'19 VSD/MSSD/MSPD recalls matched one-to-one, and the
paper's rotation/translation mAP and ADD(-S) at 0.1 d per instance) and writing
(`autosynth.eval.report`, the folder below).

Report folder::

    summary.json        {spec: {n, R@5deg, ..., AR, label, network, provenance, ...}} one entry per method
                        (``network``: learned methods only, what their checkpoint holds: name, learned
                        path, parameters, training preset and fitness; `describe.describe_run`)
    report.json         dataset, split, instance count, labels, networks, skipped instances, timings,
                        provenance (with the code version, the preset and its fitness definition)
    table.md, table.csv  the paper's Table-1 layout (learned rows named ``LABEL (NETWORK)``; CSV
                        column ``network``); an IDAM row gets a caveat under table.md
    instances.csv        one row per (method, instance): errors and the estimated pose
    results/<label>_<dataset>-<split>.csv   BOP'19 results CSV per method (`results_file_name`)
    recall_rotation.png, recall_translation.png, recall_add.png, recall_bop.png
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

from ..bop import BopDataset, GroundTruth, Instance
from ..device import available_cores, set_threads
from ..errors import InputError
from ..io import check_writable, provenance
from ..labels import fitness_label, fitness_score
from ..registration.base import available_methods
from ..registration.learned.describe import describe_spec
from ..runfolder import owned_folder
from .estimates import eval_config, method_kwargs, method_label, run_registration
from .report import write_report
from .results_csv import Estimate, read_results_csv
from .score import score


def evaluate(
    methods: Sequence[str],
    bop_root: str | os.PathLike,
    dataset: str,
    split: str = "test",
    out: str | os.PathLike | None = None,
    max_instances: int | None = None,
    config: dict | None = None,
    seed: int | None = None,
    progress: bool = False,
) -> dict:
    """Evaluate methods on a BOP split; write the report folder ``out`` when given.

    Args:
        methods: method specs (see module docstring); labels must be distinct.
        bop_root, dataset, split: the BOP data (``bop_root/dataset/split``).
        max_instances: score only the first N target instances (sorted by scene, image,
            GT index); None/0 = all.
        config: a preset dict; reads its ``eval`` section (points, VSD delta, and the
            per-method kwargs ``eval.<method>``).
        progress: show a rich progress bar.

    Returns:
        The summary dict (what ``summary.json`` holds): ``summary[spec]`` is the entry of
        the method given as ``spec`` (the string passed in ``methods``), with ``n``, the
        `SUMMARY_KEYS` (fractions in [0, 1]), ``label`` (its name in tables and file
        names), ``found``, ``skipped`` (instances the method could not be run on, scored
        as not found; each is named in ``report.json`` ``skipped`` and in a warning),
        ``seconds_per_instance``, ``dataset``, ``split``, ``provenance``.
    """
    if out is None:
        return _evaluate(methods, bop_root, dataset, split, None, max_instances, config, seed, progress)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("report output must be a folder", out)
    # one writer at a time; only a report folder is replaced (the report is replaced whole,
    # so a lock left by a killed evaluation is taken over)
    with owned_folder(out, "evaluate", takeover=True):
        return _evaluate(methods, bop_root, dataset, split, out, max_instances, config, seed, progress)


def _evaluate(methods, bop_root, dataset, split, out, max_instances, config, seed, progress) -> dict:
    """`evaluate` once the report folder is locked and checked."""
    ecfg, seed, labels, csv_inputs = _check_methods(methods, max_instances, config, seed)
    networks = {spec: describe_spec(spec) for spec in methods}  # what each learned method's checkpoint holds
    ds = BopDataset(bop_root, dataset, split, model_points=int(ecfg.get("model_points", 2048)),
                    max_observed=int(ecfg.get("observed_points", 2048)), seed=seed,
                    targets=str(ecfg.get("targets", "auto")), masks=str(ecfg.get("masks", "file")))
    if out is not None:
        check_writable(out.parent / f".{out.name}.probe")  # the report is staged in the parent, beside it
    inst_count = {(s, im, o): n for s, im, o, n in ds.targets}
    limit = int(max_instances or 0)
    selected, count = _select(ds, limit)
    reg_specs = [(spec, lab) for spec, lab in zip(methods, labels) if not spec.startswith("file:")]
    bar = _Bar(progress, count * len(reg_specs) + count + len(selected))
    with bar:
        instances, n_obs = _load_instances(ds, selected, bar, count, bool(reg_specs))
        estimates = _csv_estimates(csv_inputs, ds, selected, methods, labels, dataset)
        skipped: dict[str, list[dict]] = {lab: [] for lab in labels}
        t_methods = _register_all(reg_specs, instances, ecfg, count, bar, estimates, skipped)
        estimates = {lab: estimates[lab] for lab in labels}  # the order the methods were given in
        t0 = time.perf_counter()
        summary, rows, curves = score(ds, selected, estimates, inst_count, n_obs,
                                      delta=float(ecfg.get("vsd_delta_mm", 15.0)) * 1e-3,
                                      on_image=lambda: bar.step("scoring"))
        t_score = time.perf_counter() - t0
    prov = provenance(methods=list(methods), labels=labels, seed=seed, eval_config=ecfg,
                      bop_root=str(bop_root), dataset=dataset, split=split, max_instances=limit or None,
                      preset=(config or {}).get("preset"), fitness=fitness_score(config) if config else None,
                      fitness_label=fitness_label(fitness_score(config)) if config else None)
    result = {spec: {**summary[lab], "label": lab, "skipped": len(skipped[lab]), "dataset": dataset, "split": split,
                     **({"network": networks[spec]} if networks.get(spec) else {}), "provenance": prov}
              for spec, lab in zip(methods, labels)}
    meta = {"dataset": dataset, "split": split, "bop_root": str(bop_root), "instances": count,
            "labels": dict(zip(methods, labels)), "networks": {s: n for s, n in networks.items() if n},
            "skipped": skipped, "timing": {"registration_s": t_methods, "scoring_s": t_score}, "provenance": prov}
    if out is not None:
        names = {lab: networks[spec]["name"] for spec, lab in zip(methods, labels) if networks.get(spec)}
        write_report(out, dataset, split, estimates, summary, rows, curves, meta, result, names)
    return result


def _check_methods(methods, max_instances, config, seed) -> tuple[dict, int, list[str], dict[str, list[Estimate]]]:
    """``(eval config, seed, labels, {label: estimates read from its file:CSV})`` of the
    arguments, `InputError` on a bad count, no method, repeated names or an unknown method."""
    if max_instances is not None and int(max_instances) < 0:
        raise InputError(f"--max-instances must be >= 0 (0 = all), got {max_instances}")
    if not methods:
        raise InputError("give at least one --method")
    ecfg = eval_config(config)
    seed = int((config or {}).get("seed", 0) if seed is None else seed)
    labels = [method_label(m) for m in methods]
    if len(set(labels)) != len(labels):
        raise InputError(f"methods must have distinct names, got {labels}")
    csv_inputs = {}
    for spec, lab in zip(methods, labels):
        if spec.startswith("file:"):
            csv_inputs[lab] = read_results_csv(spec[5:])
        elif spec.partition(":")[0] not in available_methods():
            raise InputError(f"unknown method {spec!r}; valid: {', '.join(available_methods())}, file:POSES.csv")
    return ecfg, seed, labels, csv_inputs


def _select(ds: BopDataset, limit: int) -> tuple[dict[tuple[int, int], list[GroundTruth]], int]:
    """The target instances to score, ``{(scene_id, im_id): [GroundTruth, ...]}``, and their
    count: the first ``limit`` (0 = all) by scene, image and GT index."""
    selected: dict[tuple[int, int], list[GroundTruth]] = {}
    count = 0
    for s, im in ds.images():
        for g in ds.target_gts(s, im):
            if limit and count >= limit:
                break
            selected.setdefault((s, im), []).append(g)
            count += 1
    if count == 0:
        raise InputError("no target instances to evaluate", ds.split_dir)
    return selected, count


def _load_instances(ds: BopDataset, selected, bar: _Bar, count: int, needed: bool
                    ) -> tuple[list[Instance], dict[tuple[int, int, int], int]]:
    """The selected instances (source and observed target clouds) and their observed point
    counts; none when no method registers (``needed`` False: CSV inputs only)."""
    instances: list[Instance] = []
    n_obs = {}
    if not needed:
        bar.advance(count)
        return instances, n_obs
    for (s, im), gts in sorted(selected.items()):
        for g in gts:
            inst = ds.instance(s, im, g)
            instances.append(inst)
            n_obs[(s, im, g.gt_id)] = len(inst.observed)
            bar.step("loading instances")
    return instances, n_obs


def _csv_estimates(csv_inputs, ds: BopDataset, selected, methods, labels, dataset: str) -> dict[str, list[Estimate]]:
    """The rows of each results CSV on the selected images; rows naming objects the dataset
    does not have are left out with one warning."""
    estimates: dict[str, list[Estimate]] = {}
    keys = {(s, im) for s, im in selected}
    for lab in csv_inputs:
        known = [e for e in csv_inputs[lab] if e.obj_id in ds.models_info]
        unknown = [e for e in csv_inputs[lab] if e.obj_id not in ds.models_info]
        if unknown:  # the toolkit cannot score them either: said, not silently dropped
            first = unknown[0]
            ids = sorted({e.obj_id for e in unknown})
            warnings.warn(f"{methods[labels.index(lab)][5:]}: {len(unknown)} row(s) name objects that {dataset} "
                          f"does not have (obj_id {', '.join(map(str, ids[:10]))}{', ...' if len(ids) > 10 else ''}; "
                          f"first on line {first.line}); they are left out", stacklevel=3)
        estimates[lab] = [e for e in known if (e.scene_id, e.im_id) in keys]
    return estimates


def _register_all(reg_specs, instances, ecfg: dict, count: int, bar: _Bar, estimates: dict, skipped: dict
                  ) -> dict[str, float]:
    """Run every registering method on ``instances`` (in worker processes when
    ``eval.workers`` asks), filling ``estimates`` and ``skipped`` per label; returns the
    seconds each method took."""
    t_methods = {}
    workers = eval_workers(ecfg, len(reg_specs))
    if workers > 1:
        for lab, done, secs in _register_in_workers(reg_specs, instances, ecfg, workers):
            estimates[lab], t_methods[lab] = done.estimates, secs
            skipped[lab] = [dataclasses.asdict(k) for k in done.skipped]
            bar.advance(count)
    else:
        for spec, lab in reg_specs:
            t0 = time.perf_counter()
            done = run_registration(spec, instances, method_kwargs(spec, ecfg),
                                    on_step=lambda lab=lab: bar.step(f"registering: {lab}"))
            estimates[lab] = done.estimates
            skipped[lab] = [dataclasses.asdict(k) for k in done.skipped]
            t_methods[lab] = time.perf_counter() - t0
    return t_methods


def eval_workers(ecfg: dict, n_methods: int) -> int:
    """Processes registering methods at once: ``eval.workers`` (0 = one per core of this
    process), at most one per method; 1 = in this process."""
    w = int(ecfg.get("workers", 1) or 0)
    if w < 0:
        raise InputError(f"eval.workers must be >= 0, got {w}")
    return max(1, min(w or available_cores(), n_methods))


def _worker_init(threads: int) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the parent, which terminates the pool
    set_threads(threads)


def _register_task(task):
    spec, instances, kwargs = task
    t0 = time.perf_counter()
    done = run_registration(spec, instances, kwargs)
    return done, time.perf_counter() - t0


def _register_in_workers(reg_specs, instances, ecfg, workers: int):
    """Yield (label, Registered, seconds) per method, each method in one of ``workers``
    spawned processes (torch threads: the cores shared out). An interrupt or error
    terminates the pool."""
    import multiprocessing as mp

    tasks = [(spec, instances, method_kwargs(spec, ecfg)) for spec, _ in reg_specs]
    with mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(max(1, available_cores() // workers),)) as pool:
        for (_, lab), (done, secs) in zip(reg_specs, pool.imap(_register_task, tasks)):
            yield lab, done, secs


class _Bar:
    """A rich progress bar, or nothing."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total
        self._p = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._p = Progress(TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn(),
                               TimeElapsedColumn(), transient=False)
            self._p.__enter__()
            self._task = self._p.add_task("evaluating", total=self.total)
        return self

    def step(self, desc: str) -> None:
        if self._p is not None:
            self._p.update(self._task, advance=1, description=desc)

    def advance(self, n: int) -> None:
        if self._p is not None:
            self._p.update(self._task, advance=n)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)
        return False
