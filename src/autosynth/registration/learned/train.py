"""Training loop for the registration networks (BPNet, IDAM) on generated pairs.

``train(net, data, config, out, seed)`` makes a *run folder*:

* ``best.pt`` (best validation mAP at 10 deg, ties broken by the lower median rotation
  error) and ``last.pt`` (model, optimizer, step: what ``resume`` continues from);
* ``log.csv`` (one row per logged step: step, loss, seconds, and validation metrics
  on validation steps) and ``metrics.json`` (summary, validation history including the
  untrained network at step 0, best, provenance);
* ``config.yaml`` (the full config used), ``val_pairs.h5`` (the held-out pairs).

Data: the meshes of ``data`` (see `pairs.load_training_meshes`) are split once with a
seeded permutation: when there are at least 5, ``val_fraction`` of them (at least one)
is held out for validation, so validation pairs show unseen shapes; otherwise
validation uses the same shapes with unseen poses. With a BOP split
(``bop:ROOT/DATASET/SPLIT``, see `pairs.BopPairDataset`) the *images* are split the same
way (validation instances come from held-out images; with fewer than 5 images the same
instances with other point subsets) and every usable instance is a training item
(``num_shapes`` does not apply).

Fine-tuning: ``init`` (a checkpoint or a run folder: its ``best.pt``) gives the initial
weights instead of the seeded random ones; the optimizer is fresh and the step count
starts at 0. The checkpoint must hold the same network with the same
``registration.NET`` config; its path and SHA-256 go into the provenance
(``config.yaml``, ``metrics.json`` ``init``, the checkpoints' ``extra``). Training batch ``s`` holds pairs
``s*B ... s*B+B-1`` of the training stream (fresh poses every step), made by
DataLoader workers; the stream is a pure function of ``(seed, index)``, so a resumed
run sees exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ... import seeding
from ...device import peak_rss_mb
from ...errors import InputError
from ...geometry.rotations import rotation_error_deg  # one definition, shared with the evaluation
from ...shapes import check_shape
from ..pairs.bop_items import load_bop_items, parse_bop_split
from ..pairs.cache import read_pairs, write_pairs
from ..pairs.datasets import BopPairDataset, PairDataset
from ..pairs.make import Pair, PairConfig
from ..pairs.meshes import load_training_meshes
from . import models

TRAIN_DEFAULTS: dict[str, Any] = {
    "num_shapes": 256,
    "iterations": 600,
    "batch_size": 8,
    "lr": 0.001,
    "weight_decay": 0.0001,
    "val_pairs": 32,
    "val_every": 200,
    "val_fraction": 0.1,
    "checkpoint_every": 200,
    "log_every": 10,
    "workers": 1,
    "val_data": None,
    "val_instances": 64,
    "val_scenes": 3,
    "val_images": 4,
}
CSV_FIELDS = ["step", "loss", "seconds", "R@5deg", "R@10deg", "R@20deg", "rot_median_deg", "trans_median_rel",
              "scenes_R@10deg", "scenes_rot_median_deg"]


def train_config(section: dict | None) -> dict:
    cfg = dict(TRAIN_DEFAULTS)
    for k, v in (section or {}).items():
        if k not in cfg:
            raise InputError(f"registration.train: unknown key {k!r}; valid: {', '.join(sorted(cfg))}")
        cfg[k] = v
    for k in ("iterations", "batch_size", "val_pairs", "val_every", "checkpoint_every", "log_every", "num_shapes",
              "val_instances", "val_scenes", "val_images"):
        if int(cfg[k]) <= 0:
            raise InputError(f"registration.train.{k} must be positive, got {cfg[k]}")
    if int(cfg["workers"]) < 0 or not (0 <= float(cfg["val_fraction"]) < 1):
        raise InputError("registration.train: need workers >= 0 and 0 <= val_fraction < 1")
    return cfg


# ------------------------------------------------------------------------ metrics
def pose_metrics(pred: np.ndarray, gt: np.ndarray, scale: np.ndarray) -> dict[str, float]:
    """Summary of predicted vs true poses (P,4,4); ``scale`` (P,) = object radius in metres.

    Keys: ``R@5deg``, ``R@10deg``, ``R@20deg`` (fraction of pairs with a rotation error
    below the threshold, BPNet's "mAP"), ``rot_median_deg``, ``rot_mean_deg``,
    ``trans_median_m``, ``trans_median_rel`` (translation error / object diameter), ``n``.
    """
    dims = check_shape(pred, "P 4 4", "pred")
    check_shape(gt, "P 4 4", "gt", dims)
    check_shape(scale, "P", "scale", dims)
    re = rotation_error_deg(pred[:, :3, :3], gt[:, :3, :3])
    re = np.where(np.isfinite(re), re, 180.0)
    te = np.linalg.norm(pred[:, :3, 3] - gt[:, :3, 3], axis=1)
    te = np.where(np.isfinite(te), te, np.inf)
    return {
        "n": int(len(re)),
        "R@5deg": float(np.mean(re < 5)),
        "R@10deg": float(np.mean(re < 10)),
        "R@20deg": float(np.mean(re < 20)),
        "rot_median_deg": float(np.median(re)),
        "rot_mean_deg": float(np.mean(re)),
        "trans_median_m": float(np.median(te)),
        "trans_median_rel": float(np.median(te / (2 * np.asarray(scale)))),
    }


def evaluate_pairs(spec, model, pairs: list[Pair], device: str = "cpu", batch_size: int = 16) -> tuple[dict[str, float], np.ndarray]:
    """Validation metrics of ``model`` on ``pairs`` (eval mode), and the predicted poses (P,4,4)."""
    import torch

    was = model.training
    model.eval()
    preds = []
    try:
        for i in range(0, len(pairs), batch_size):
            chunk = pairs[i : i + batch_size]
            src = torch.from_numpy(np.stack([p.source for p in chunk])).to(device)
            tgt = torch.from_numpy(np.stack([p.target for p in chunk])).to(device)
            feats = None
            if chunk[0].features is not None:
                feats = tuple(torch.from_numpy(np.stack([p.features[j] for p in chunk])).to(device) for j in (0, 1))
            preds.append(models.predict_poses(spec, model, src, tgt, feats)[0])
    finally:
        model.train(was)
    pred = np.concatenate(preds)
    gt = np.stack([p.pose for p in pairs])
    scale = np.array([p.info.get("scale", 1.0) for p in pairs])
    return pose_metrics(pred, gt, scale), pred


#: prefix of the validation metrics measured on the BOP-format validation split (``val_data``)
BOP_VAL = "scenes_"


def bop_val_pairs(val_data: str, pcfg: PairConfig, seed: int, count: int, dense, progress: bool = False) -> list[Pair]:
    """The first ``count`` pairs (seeded order) of every usable instance of the BOP split
    ``val_data`` (``bop:ROOT/DATASET/SPLIT``), made as `BopPairDataset` makes them: the
    observed depth crop and model points resampled exactly as the Registrar does at test
    time, with the dense features when the network takes them."""
    split = parse_bop_split(val_data)
    if split is None:
        raise InputError("registration.train.val_data must name a BOP split bop:ROOT/DATASET/SPLIT "
                         "(`autosynth train` renders one from a mesh folder such as data:common_meshes)", str(val_data))
    items, model_pts = load_bop_items(split, pcfg, seed, progress=progress)
    order = sorted(seeding.rng(seed, "scenes-val").permutation(len(items))[: int(count)])
    ds = BopPairDataset([items[i] for i in order], model_pts, pcfg, seed, split="scenes-val", features=dense)
    return [ds.pair(i) for i in range(len(order))]


def _better(a: dict | None, b: dict, prefix: str = "") -> bool:
    """Is validation result b better than a (R@10deg, then lower median rotation error), on
    the metrics named ``prefix + key`` (``scenes_``: the BOP-format validation split)?"""
    if not a:
        return True
    r, med = prefix + "R@10deg", prefix + "rot_median_deg"
    return (b[r], -b[med]) > (a.get(r, -1.0), -a.get(med, math.inf))


# -------------------------------------------------------------------------- train
def split_meshes(meshes: list, seed: int, val_fraction: float) -> tuple[list, list]:
    """(train, validation) meshes: a seeded permutation, ``val_fraction`` held out when >= 5."""
    if len(meshes) < 5 or val_fraction <= 0:
        return meshes, meshes
    perm = seeding.rng(seed, "split").permutation(len(meshes))
    n_val = max(1, int(round(val_fraction * len(meshes))))
    return [meshes[i] for i in perm[n_val:]], [meshes[i] for i in perm[:n_val]]


def _batch_to_device(batch: dict, device: str):
    import torch

    src = batch["source"].to(device=device, dtype=torch.float32)
    tgt = batch["target"].to(device=device, dtype=torch.float32)
    pose = batch["pose"].to(device=device, dtype=torch.float32)
    return src, tgt, pose


def _worker_quiet_sigterm(_worker_id: int) -> None:
    """DataLoader worker init: SIGTERM ends a worker the way Ctrl-C does (torch's worker loop
    exits quietly on KeyboardInterrupt). A SIGTERM sent to the whole process group (``kill --
    -PGID``, a batch scheduler) otherwise kills the workers by signal before the main process
    has stopped, and torch reports their death (a traceback) instead of the interruption.
    The DataLoader's own ``terminate()`` of a stuck worker still ends it."""
    import signal

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)


def _write_csv(path: Path, rows: list[dict]) -> None:
    from ...io import write_text

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r.get(k, "")) for k in CSV_FIELDS})
    write_text(path, buf.getvalue())


def _read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        rows = []
        for r in csv.DictReader(fh):
            rows.append({k: (float(v) if v not in ("", None) and k != "step" else (int(v) if k == "step" else None)) for k, v in r.items()})
        return rows


def _read_init(init: str | os.PathLike, net: str, ncfg: dict) -> tuple[dict, dict]:
    """(checkpoint, provenance record) of a fine-tuning start; `InputError` unless it holds
    ``net`` with exactly the network config ``ncfg``."""
    import json

    from ...io import dumps_json, sha256_file

    ck = models.read_checkpoint(init)  # a run folder means its best.pt; missing / unreadable files fail here
    path = Path(ck["path"])
    if ck["net"] != net:
        raise InputError(f"--init: checkpoint holds a {ck['net']!r} network, not {net!r}", path)
    want = json.loads(dumps_json(ncfg))
    if ck["net_config"] != want:
        diff = sorted(k for k in set(want) | set(ck["net_config"]) if ck["net_config"].get(k) != want.get(k))
        raise InputError(f"--init: checkpoint's {net} architecture differs from this preset's registration.{net} ("
                         + ", ".join(f"{k}: {ck['net_config'].get(k)!r} there vs {want.get(k)!r} here" for k in diff)
                         + ")", path)
    info = {"checkpoint": str(path.resolve()), "sha256": sha256_file(path), "net": ck["net"],
            "step": int(ck.get("step", 0)), "data": (ck.get("extra") or {}).get("data"),
            "best": (ck.get("best") or {}).get("val")}
    return ck, info


def train(net: str, data: str | os.PathLike, config: dict, out: str | os.PathLike, seed: int = 0, resume: bool = False,
          progress: bool = True, meshes: list | None = None, init: str | os.PathLike | None = None,
          val_scenes=None) -> Path:
    """Train network ``net`` (``bpnet`` | ``idam``) on pairs from ``data``; returns the run folder.

    Args:
        net: registered network name.
        data: D.h5, a mesh folder or a POLICY.json (see `pairs.load_training_meshes`), or a
            BOP split ``bop:ROOT/DATASET/SPLIT`` (see `pairs.BopPairDataset`).
        config: a full preset (its ``registration`` section, ``device``, ``threads``).
        out: run folder; must be empty or absent unless ``resume``.
        seed: the run's one seed (data split, pair stream, initial weights, IDAM sampling).
        resume: continue from ``out/last.pt`` (same net; the iteration budget may grow);
            an absent or empty ``out`` simply starts the run.
        progress: show a progress bar (stderr).
        meshes: already loaded unit-sphere meshes (skips loading ``data``; for library use).
        init: fine-tune: start from this checkpoint's (or run folder's best.pt) weights with
            a fresh optimizer; same network and network config required; not with ``resume``.
        val_scenes: callable ``(folder, val_data) -> "bop:..."`` that renders validation
            scenes of ``registration.train.val_data`` (a mesh or BOP models folder) into
            ``folder`` (``RUN/val_scenes``) and names their split; given by the CLI and the
            pipeline, which may use the scene renderer. Not needed when ``val_data`` is
            already a ``bop:`` split or null.

    Checkpoint choice: with ``registration.train.val_data`` set, ``best.pt`` is the
    checkpoint with the best R@10deg on that BOP-format validation split (scenes of
    objects that are not evaluation objects, scored with the test-time pose head; metrics
    prefixed ``scenes_`` in the history and log), else on the held-out D_syn pairs. Both
    curves are logged and drawn in ``learning_curve.png``.
    """
    import torch
    import yaml

    from ...device import available_cores, pick_device, set_threads
    from ...io import check_writable, dumps_json, provenance, write_json, write_text

    spec = models.get_net(net)
    reg = dict(config.get("registration") or {})
    pcfg = PairConfig.from_config(reg.get("pairs"))
    ncfg = models.net_config(net, reg.get(net))
    dense = models.dense_features_for(ncfg)  # features: fpfh_dense: FPFH of the dense clouds, made with each pair
    tcfg = train_config(reg.get("train"))
    device = pick_device(config.get("device", "auto"))
    threads = int(config.get("threads", 0) or 0)
    if not threads and device == "cpu" and int(tcfg["workers"]):
        # the DataLoader workers render pairs on cores of their own: torch's threads on every core
        # as well oversubscribe them, and each op waits for its slowest thread (2 cores, 1 worker:
        # 0.47-0.51 s per quick BPNet step with 1 thread, 0.65 s with 2; docs/registration.md)
        threads = max(1, available_cores() - int(tcfg["workers"]))
    set_threads(threads)

    out = Path(out)
    last_path = out / models.LAST
    if init is not None and resume:
        raise InputError("--init and --resume are mutually exclusive (--resume continues a run, weights included; "
                         "--init starts a new one from another run's weights)")
    if out.exists() and not out.is_dir():
        raise InputError("output run folder is a file", out)
    if resume and not last_path.is_file():
        if out.is_dir() and any(out.iterdir()):
            raise InputError(f"--resume: this run folder has files but no {models.LAST} to resume from", out)
        resume = False  # nothing to resume yet: start the run
    if not resume and out.is_dir() and any(out.iterdir()):
        raise InputError("output run folder is not empty (use --resume to continue it, or another --out)", out)
    init_ck, init_info = (None, None) if init is None else _read_init(init, net, ncfg)

    # everything that can fail on bad input happens before the run folder is made
    bop = parse_bop_split(data) if meshes is None else None
    if bop is not None:
        items, model_pts = load_bop_items(bop, pcfg, seed, progress=progress)
        images = sorted({(it.scene_id, it.im_id) for it in items})
        train_im, val_im = (set(x) for x in split_meshes(images, seed, float(tcfg["val_fraction"])))
        train_items = [it for it in items if (it.scene_id, it.im_id) in train_im]
        val_items = [it for it in items if (it.scene_id, it.im_id) in val_im]
        train_ds = BopPairDataset(train_items, model_pts, pcfg, seed, split="train", features=dense)
        val_ds = BopPairDataset(val_items, model_pts, pcfg, seed, split="val", features=dense)
        held_out = val_im != train_im  # False with fewer than 5 images: same instances, other subsets
        sizes = {"train_shapes": len({it.obj_id for it in train_items}),
                 "val_shapes": len({it.obj_id for it in val_items}) if held_out else 0,
                 "train_instances": len(train_items), "val_instances": len(val_items) if held_out else 0,
                 "train_images": len(train_im), "val_images": len(val_im) if held_out else 0}
    else:
        if meshes is None:
            meshes = load_training_meshes(data, int(tcfg["num_shapes"]), seed)
        train_meshes, val_meshes = split_meshes(list(meshes), seed, float(tcfg["val_fraction"]))
        train_ds = PairDataset(train_meshes, pcfg, seed, split="train", features=dense)
        val_ds = PairDataset(val_meshes, pcfg, seed, split="val", features=dense)
        sizes = {"train_shapes": len(train_meshes), "val_shapes": len(val_meshes) if val_meshes is not train_meshes else 0}

    model = models.init_weights(spec.build(ncfg), seed)
    if init_ck is not None:
        try:
            model.load_state_dict(init_ck["model"], strict=True)
        except RuntimeError as e:
            raise InputError(f"--init: checkpoint weights do not fit a {net} network with this preset's "
                             f"registration.{net}: {str(e).splitlines()[0][:200]}", init_ck["path"]) from None
    model = model.to(device)
    out.mkdir(parents=True, exist_ok=True)
    check_writable(out / "metrics.json")

    opt = torch.optim.Adam(model.parameters(), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"]),
                           foreach=True)  # the multi-tensor update: one kernel per op for all parameters
    step, best, history = 0, None, []
    rows: list[dict] = []
    if resume:
        ck = models.read_checkpoint(last_path)
        if ck["net"] != net:
            raise InputError(f"--resume: run folder holds a {ck['net']!r} run, not {net!r}", out)
        if ck["net_config"] != ncfg:
            raise InputError(f"--resume: network config differs from the run's ({ck['net_config']} vs {ncfg})", out)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        best = ck["best"].get("val") or None
        history = list(ck["extra"].get("history", []))
        init_info = ck["extra"].get("init") or None  # a resumed fine-tuning run keeps its init record
        rows = [r for r in _read_csv(out / "log.csv") if int(r["step"]) <= step]

    full_cfg = dict(config)
    prov = provenance(kind="registration_training", net=net, data=str(data), seed=int(seed),
                      **({"init": init_info} if init_info else {}))
    write_text(out / "config.yaml", "# " + dumps_json(prov, indent=None) + "\n" + yaml.safe_dump(full_cfg, sort_keys=False))

    val_data = tcfg.get("val_data")
    scene_pairs: list[Pair] = []
    if val_data:
        if not str(val_data).startswith("bop:") and parse_bop_split(val_data) is None:
            if val_scenes is None:
                raise InputError("registration.train.val_data names no BOP split (bop:ROOT/DATASET/SPLIT) and no "
                                 "renderer was given to make one from it", str(val_data))
            val_data = val_scenes(out / "val_scenes", val_data)
        scene_file = out / "scenes_val_pairs.h5"
        if scene_file.is_file():
            scene_pairs = read_pairs(scene_file)
        else:
            scene_pairs = bop_val_pairs(val_data, pcfg, seed, int(tcfg["val_instances"]), dense, progress)
            write_pairs(scene_file, scene_pairs, {"seed": int(seed), "data": str(val_data)})
        sizes["scenes_val_instances"] = len(scene_pairs)

    val_file = out / "val_pairs.h5"
    if val_file.is_file():
        val_pairs = read_pairs(val_file)
        if dense is not None and val_pairs[0].features is None:
            raise InputError("validation pairs have no point features, but features: fpfh_dense needs them: "
                             "this run folder was started with other features", val_file)
    else:
        val_pairs = [val_ds.pair(i) for i in range(int(tcfg["val_pairs"]))]
        write_pairs(val_file, val_pairs, {"seed": int(seed), "data": str(data)})

    def save(path: Path, with_opt: bool) -> None:
        models.save_checkpoint(path, net=net, net_cfg=ncfg, pair_cfg=vars(pcfg) | {"object_size": list(pcfg.object_size), "image_fill": list(pcfg.image_fill)},
                               model=model, optimizer=opt if with_opt else None, step=step,
                               best={"val": best} if best else {},
                               extra={"history": history, "seed": int(seed), "data": str(data)}
                               | ({"init": init_info} if init_info else {}))

    def validate() -> dict:
        nonlocal best
        m, _ = evaluate_pairs(spec, model, val_pairs, device)
        if scene_pairs:
            m |= {BOP_VAL + k: v for k, v in evaluate_pairs(spec, model, scene_pairs, device)[0].items()}
        m["step"] = step
        history.append(m)
        if step > 0 and _better(best, m, BOP_VAL if scene_pairs else ""):
            best = dict(m)
            save(out / models.BEST, with_opt=False)
        return m

    iterations = int(tcfg["iterations"])
    B = int(tcfg["batch_size"])
    t_start = time.perf_counter()
    if not history:
        m0 = validate()  # the untrained network
        rows.append({"step": 0, "loss": None, "seconds": 0.0, **m0})
    loader = torch.utils.data.DataLoader(
        train_ds, batch_size=B, sampler=range(step * B, iterations * B), num_workers=int(tcfg["workers"]),
        persistent_workers=False, prefetch_factor=2 if int(tcfg["workers"]) else None,
        generator=seeding.torch_generator(seed, "loader"),  # its workers' base seed: not from the global RNG
        worker_init_fn=_worker_quiet_sigterm if int(tcfg["workers"]) else None,
    )
    model.train()
    losses: list[float] = []
    skipped = 0
    steps_run = 0
    t_loop = time.perf_counter()
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(TextColumn(f"train {net}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                   TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                   disable=not progress, transient=False, console=Console(stderr=True))
    with bar:
        task = bar.add_task("train", total=iterations, completed=step, loss="-")
        for batch in loader:
            src, tgt, pose = _batch_to_device(batch, device)
            n = models.normalise(src, tgt)
            R = pose[:, :3, :3]
            t_n = models.normalise_pose(R, pose[:, :3, 3], n)
            gen = seeding.torch_generator(seed, "step", step)
            extra = {}
            if "source_features" in batch:
                extra["features"] = (batch["source_features"].to(device), batch["target_features"].to(device))
            value, stats = spec.loss(model, n.src, n.tgt, R, t_n, gen, **extra)
            opt.zero_grad(set_to_none=True)
            if torch.isfinite(value):
                value.backward()
                opt.step()
                losses.append(float(value.detach()))
            else:
                skipped += 1
            step += 1
            steps_run += 1
            bar.update(task, completed=step, loss=f"{losses[-1]:.3f}" if losses else "nan")
            row = None
            if step % int(tcfg["log_every"]) == 0 or step == iterations:
                recent = losses[-int(tcfg["log_every"]):]
                row = {"step": step, "loss": float(np.mean(recent)) if recent else None,
                       "seconds": time.perf_counter() - t_start}
            if step % int(tcfg["val_every"]) == 0 or step == iterations:
                m = validate()
                row = (row or {"step": step, "loss": None, "seconds": time.perf_counter() - t_start}) | m
            if row:
                rows.append(row)
            if step % int(tcfg["checkpoint_every"]) == 0 or step == iterations:
                save(last_path, with_opt=True)
                _write_csv(out / "log.csv", rows)
    loop_s = time.perf_counter() - t_loop
    if best is None and history:
        best = dict(history[-1])
        save(out / models.BEST, with_opt=False)
    save(last_path, with_opt=True)
    _write_csv(out / "log.csv", rows)
    summary = {
        "net": net,
        "data": str(data),
        "seed": int(seed),
        "steps": step,
        "steps_this_run": steps_run,
        "skipped_nonfinite": skipped,
        "seconds": time.perf_counter() - t_start,
        "iters_per_s": steps_run / loop_s if loop_s > 0 and steps_run else None,
        "threads": torch.get_num_threads(),
        **sizes,
        "init": init_info,
        "untrained": history[0] if history else None,
        "final": history[-1] if history else None,
        "best": best,
        "history": history,
        "net_config": ncfg,
        "pair_config": vars(pcfg),
        "train_config": tcfg,
        "peak_rss_mb": peak_rss_mb(),
        "device": device,
        "provenance": prov,
    }
    write_json(out / "metrics.json", summary)
    from ...viz import learning_curve

    learning_curve(history, out / "learning_curve.png", title=f"{net} on {Path(str(data)).name}")
    return out
