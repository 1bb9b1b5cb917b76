# long because: the training loop of every registration network with its run folder (resume, fine-tuning start, validation on scenes, checkpoint choice); its parts share the run state
"""Training loop for the registration networks (BPNet, IDAM) on generated pairs.

``train(net, data, config, out, seed)`` makes a *run folder*:

* ``best.pt`` (best validation mAP at 10 deg, ties broken by the lower median rotation
  error; after step 0 only, unless ``init`` gave step 0 trained weights: a fine-tuning run keeps
  its start when nothing validates better) and ``last.pt`` (model, optimizer, step: what ``resume`` continues from);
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
``registration.NET`` config, with one exception: a BPNet ``learned: fpfh_metric``
checkpoint starts a ``learned: metric_dgcnn`` run with its metric (`bpnet.metric_start`:
the same config but for ``learned`` and the DGCNN's sizes), BPNet's network on top from
the seed with its gain at 0, so the untrained run matches exactly as the metric did
(``init`` records ``part: metric``). The checkpoint's path and SHA-256 go into the provenance
(``config.yaml``, ``metrics.json`` ``init``, the checkpoints' ``extra``). Training batch ``s`` holds pairs
``s*B ... s*B+B-1`` of the training stream (fresh poses every step), made by
DataLoader workers; the stream is a pure function of ``(seed, index)``, so a resumed
run sees exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

from ... import seeding
from ...array_checks import check_shape
from ...device import available_cores, peak_rss_mb, pick_device, set_threads
from ...errors import InputError
from ...geometry.rotations import rotation_error_deg  # one definition, shared with the evaluation
from ...io import check_writable, dumps_json, provenance, sha256_file, write_json, write_text
from ...labels import fitness_score, network_name
from ...nn.averaging import WeightAverage
from ...viz import learning_curve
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
    "ema": 0.0,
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
    if not 0.0 <= float(cfg["ema"]) < 1.0:
        raise InputError(f"registration.train.ema must be in [0, 1) (0 = no weight average), got {cfg['ema']}")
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


def optimizer_step(spec, model, opt, batch: dict, device: str, generator) -> float | None:
    """One training step of ``model`` on a collated batch of pairs: the loss in the
    Match-Normalised frame (``generator``: the step's random draws), backward and ``opt``'s
    step; the loss, or None when it is not finite (then nothing is updated). The training loop
    and the registration fitness (`autosynth.fitness.registration`) step with it."""
    import torch

    src, tgt, pose = _batch_to_device(batch, device)
    n = models.normalise(src, tgt)
    R = pose[:, :3, :3]
    t_n = models.normalise_pose(R, pose[:, :3, 3], n)
    extra = {}
    if "source_features" in batch:
        extra["features"] = (batch["source_features"].to(device), batch["target_features"].to(device))
    value, _ = spec.loss(model, n.src, n.tgt, R, t_n, generator, **extra)
    opt.zero_grad(set_to_none=True)
    if not torch.isfinite(value):
        return None
    value.backward()
    opt.step()
    return float(value.detach())


def _worker_quiet_sigterm(_worker_id: int) -> None:
    """DataLoader worker init: SIGTERM ends a worker the way Ctrl-C does (torch's worker loop
    exits quietly on KeyboardInterrupt). A SIGTERM sent to the whole process group (``kill --
    -PGID``, a batch scheduler) otherwise kills the workers by signal before the main process
    has stopped, and torch reports their death (a traceback) instead of the interruption.
    The DataLoader's own ``terminate()`` of a stuck worker still ends it."""
    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)


def _write_csv(path: Path, rows: list[dict]) -> None:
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
    ck = models.read_checkpoint(init)  # a run folder means its best.pt; missing / unreadable files fail here
    path = Path(ck["path"])
    if ck["net"] != net:
        raise InputError(f"--init: checkpoint holds a {ck['net']!r} network, not {net!r}", path)
    want = json.loads(dumps_json(ncfg))
    # a checkpoint saved before a config key existed holds that key's default
    have = json.loads(dumps_json(models.net_config(net, ck["net_config"])))
    partial = net == "bpnet" and _bpnet().metric_start(have, want)  # a trained metric starts metric_dgcnn
    if have != want and not partial:
        diff = sorted(k for k in set(want) | set(have) if have.get(k) != want.get(k))
        raise InputError(f"--init: checkpoint's {net} architecture differs from this preset's registration.{net} ("
                         + ", ".join(f"{k}: {have.get(k)!r} there vs {want.get(k)!r} here" for k in diff)
                         + ")", path)
    info = {"checkpoint": str(path.resolve()), "sha256": sha256_file(path), "net": ck["net"],
            "step": int(ck.get("step", 0)), "data": (ck.get("extra") or {}).get("data"),
            "best": (ck.get("best") or {}).get("val")}
    if partial:  # only the metric's weights are taken; BPNet's network starts from the seed, its gain at 0
        info |= {"learned": have["learned"], "part": "metric"}
        ck = dict(ck, init_part="metric")
    return ck, info


def _bpnet():
    from . import bpnet  # lazy: loads torch

    return bpnet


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
    from ...config import dump_yaml

    spec = models.get_net(net)
    reg = dict(config.get("registration") or {})
    pcfg = PairConfig.from_config(reg.get("pairs"))
    ncfg = models.net_config(net, reg.get(net))
    dense = models.dense_features_for(ncfg)  # features: fpfh_dense: FPFH of the dense clouds, made with each pair
    tcfg = train_config(reg.get("train"))
    device = pick_device(config.get("device", "auto"))
    _set_train_threads(config, device, tcfg)
    out = Path(out)
    resume = _check_run_folder(out, resume, init)
    init_ck, init_info = (None, None) if init is None else _read_init(init, net, ncfg)

    # everything that can fail on bad input happens before the run folder is made
    bop = parse_bop_split(data) if meshes is None else None
    if bop is not None:
        train_ds, val_ds, sizes = _bop_datasets(bop, pcfg, tcfg, seed, dense, progress)
    else:
        train_ds, val_ds, sizes = _mesh_datasets(data, meshes, pcfg, tcfg, seed, dense)
    model = _initial_model(spec, net, ncfg, seed, init_ck).to(device)
    out.mkdir(parents=True, exist_ok=True)
    check_writable(out / "metrics.json")

    run = _Run(net, spec, model, tcfg, pcfg, ncfg, out, seed, data, device, init_info)
    # what reports name the run by (autosynth.registration.learned.describe): the preset and the
    # search's fitness definition of the command that trained it
    run.origin = {"preset": config.get("preset"), "fitness_score": fitness_score(config)}
    if resume:
        run.resume()
    prov = provenance(kind="registration_training", net=net, data=str(data), seed=int(seed),
                      **({"init": run.init_info} if run.init_info else {}))
    write_text(out / "config.yaml", "# " + dumps_json(prov, indent=None) + "\n" + dump_yaml(dict(config)))
    if tcfg.get("val_data"):
        run.scene_pairs = _scene_val_pairs(out, tcfg, pcfg, seed, dense, progress, val_scenes)
        sizes["scenes_val_instances"] = len(run.scene_pairs)
    run.val_pairs = _val_pairs(out, val_ds, tcfg, seed, data, dense)
    run.fit(train_ds, progress)
    run.finish(sizes, prov)
    return out


def _set_train_threads(config: dict, device: str, tcfg: dict) -> None:
    """Torch's threads for a training run: the config's ``threads``, else (0) all cores but
    the DataLoader workers' on CPU."""
    threads = int(config.get("threads", 0) or 0)
    if not threads and device == "cpu" and int(tcfg["workers"]):
        # the DataLoader workers render pairs on cores of their own: torch's threads on every core
        # as well oversubscribe them, and each op waits for its slowest thread (2 cores, 1 worker:
        # 0.47-0.51 s per quick BPNet step with 1 thread, 0.65 s with 2; docs/registration.md)
        threads = max(1, available_cores() - int(tcfg["workers"]))
    set_threads(threads)


def _check_run_folder(out: Path, resume: bool, init) -> bool:
    """Whether the run continues ``out`` (``resume`` and a ``last.pt`` to resume from);
    `InputError` for a folder that can be neither started nor resumed."""
    last_path = out / models.LAST
    if init is not None and resume:
        raise InputError("--init and --resume are mutually exclusive (--resume continues a run, weights included; "
                         "--init starts a new one from another run's weights)")
    if out.exists() and not out.is_dir():
        raise InputError("output run folder is a file", out)
    if resume and not last_path.is_file():
        if out.is_dir() and any(out.iterdir()):
            # killed before its first checkpoint: nothing to continue, so the run starts over in
            # its folder (what a training writes is removed first; anything else is refused)
            left = _clear_unstarted_run(out)
            if left:
                raise InputError(f"--resume: this run folder has no {models.LAST} to resume from and holds files "
                                 f"a training does not write ({', '.join(left[:5])}); choose another --out", out)
        resume = False  # nothing to resume yet: start the run
    if not resume and out.is_dir() and any(out.iterdir()):
        raise InputError("output run folder is not empty (use --resume to continue it, or another --out)", out)
    return resume


#: what a training writes in its run folder before and after its first checkpoint (`train`)
RUN_FILES = ("config.yaml", "val_pairs.h5", "scenes_val_pairs.h5", "val_scenes", "log.csv", "metrics.json",
             "learning_curve.png", models.BEST, ".autosynth-run.json")


def _clear_unstarted_run(out: Path) -> list[str]:
    """Remove from ``out`` (a run killed before its first ``last.pt``) what a training writes
    (`RUN_FILES`, and its atomic writers' hidden temporary files ``.NAME.*``); returns the
    names of the other entries, which are kept (the caller refuses the folder then)."""
    import shutil

    other = []
    for p in sorted(out.iterdir()):
        if p.name in RUN_FILES or any(p.name.startswith(f".{n}.") for n in (*RUN_FILES, models.LAST)):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        else:
            other.append(p.name)
    return other


def _bop_datasets(bop, pcfg: PairConfig, tcfg: dict, seed: int, dense, progress: bool):
    """(training, validation datasets, sizes) of a BOP split: its images split by `split_meshes`."""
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
    return train_ds, val_ds, sizes


def _mesh_datasets(data, meshes: list | None, pcfg: PairConfig, tcfg: dict, seed: int, dense):
    """(training, validation datasets, sizes) of training meshes (``meshes``, else loaded from ``data``)."""
    if meshes is None:
        meshes = load_training_meshes(data, int(tcfg["num_shapes"]), seed)
    train_meshes, val_meshes = split_meshes(list(meshes), seed, float(tcfg["val_fraction"]))
    train_ds = PairDataset(train_meshes, pcfg, seed, split="train", features=dense)
    val_ds = PairDataset(val_meshes, pcfg, seed, split="val", features=dense)
    sizes = {"train_shapes": len(train_meshes), "val_shapes": len(val_meshes) if val_meshes is not train_meshes else 0}
    return train_ds, val_ds, sizes


def _initial_model(spec, net: str, ncfg: dict, seed: int, init_ck: dict | None):
    """The network to train: seeded initial weights, or those of the ``--init`` checkpoint."""
    model = models.init_weights(spec.build(ncfg), seed)
    if init_ck is not None and init_ck.get("init_part") == "metric":  # metric_dgcnn from an fpfh_metric run
        part = _bpnet().metric_state(init_ck["model"])
        missing, unexpected = model.load_state_dict(part, strict=False)
        if unexpected or any(_bpnet().metric_state({k: None for k in missing})):
            raise InputError(f"--init: the checkpoint's metric does not fit this preset's registration.{net} "
                             f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})", init_ck["path"])
    elif init_ck is not None:
        try:
            model.load_state_dict(init_ck["model"], strict=True)
        except RuntimeError as e:
            raise InputError(f"--init: checkpoint weights do not fit a {net} network with this preset's "
                             f"registration.{net}: {str(e).splitlines()[0][:200]}", init_ck["path"]) from None
    return model


def _scene_val_pairs(out: Path, tcfg: dict, pcfg: PairConfig, seed: int, dense, progress: bool,
                     val_scenes) -> list[Pair]:
    """The validation pairs of ``registration.train.val_data`` (rendered by ``val_scenes`` when it
    names no BOP split), read from the run folder when it holds them already."""
    val_data = tcfg.get("val_data")
    if not str(val_data).startswith("bop:") and parse_bop_split(val_data) is None:
        if val_scenes is None:
            raise InputError("registration.train.val_data names no BOP split (bop:ROOT/DATASET/SPLIT) and no "
                             "renderer was given to make one from it", str(val_data))
        val_data = val_scenes(out / "val_scenes", val_data)
    scene_file = out / "scenes_val_pairs.h5"
    if scene_file.is_file():
        return read_pairs(scene_file)
    scene_pairs = bop_val_pairs(val_data, pcfg, seed, int(tcfg["val_instances"]), dense, progress)
    write_pairs(scene_file, scene_pairs, {"seed": int(seed), "data": str(val_data)})
    return scene_pairs


def _val_pairs(out: Path, val_ds, tcfg: dict, seed: int, data, dense) -> list[Pair]:
    """The held-out validation pairs: made from ``val_ds`` once, then read from the run folder."""
    val_file = out / "val_pairs.h5"
    if val_file.is_file():
        val_pairs = read_pairs(val_file)
        if dense is not None and val_pairs[0].features is None:
            raise InputError("validation pairs have no point features, but features: fpfh_dense needs them: "
                             "this run folder was started with other features", val_file)
        return val_pairs
    val_pairs = [val_ds.pair(i) for i in range(int(tcfg["val_pairs"]))]
    write_pairs(val_file, val_pairs, {"seed": int(seed), "data": str(data)})
    return val_pairs


class _Run:
    """One training run's state (model, optimizer, step, best, validation history, log
    rows) and the files it writes into its folder ``out``."""

    def __init__(self, net: str, spec, model, tcfg: dict, pcfg: PairConfig, ncfg: dict, out: Path, seed: int,
                 data, device: str, init_info: dict | None):
        import torch

        self.net, self.spec, self.model, self.tcfg, self.pcfg, self.ncfg = net, spec, model, tcfg, pcfg, ncfg
        self.out, self.seed, self.data, self.device, self.init_info = out, seed, data, device, init_info
        self.opt = torch.optim.Adam(model.parameters(), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"]),
                                    foreach=True)  # the multi-tensor update: one kernel per op for all parameters
        # registration.train.ema > 0: validation and every checkpoint's "model" are the moving
        # average of the weights; last.pt keeps the trained weights as "train_model" for --resume
        ema = float(tcfg.get("ema", 0.0))
        self.averaged = copy.deepcopy(model) if ema > 0 else None
        self.average = WeightAverage(model, self.averaged, ema) if ema > 0 else None
        self.step, self.best, self.history = 0, None, []
        self.rows: list[dict] = []
        self.val_pairs: list[Pair] = []
        self.scene_pairs: list[Pair] = []
        self.losses: list[float] = []
        self.skipped = 0
        self.steps_run = 0
        self.t_start = self.loop_s = 0.0
        self.origin: dict = {}

    @property
    def scored(self):
        """The network that is validated and saved as "model": the weight average, else the trained one."""
        return self.averaged if self.averaged is not None else self.model

    @property
    def last_path(self) -> Path:
        return self.out / models.LAST

    def resume(self) -> None:
        """Continue from ``last.pt``: weights, optimizer, step, best, history, log rows."""
        ck = models.read_checkpoint(self.last_path)
        if ck["net"] != self.net:
            raise InputError(f"--resume: run folder holds a {ck['net']!r} run, not {self.net!r}", self.out)
        if models.net_config(self.net, ck["net_config"]) != self.ncfg:  # keys newer than the run: their defaults
            raise InputError(f"--resume: network config differs from the run's ({ck['net_config']} vs {self.ncfg})", self.out)
        if (self.averaged is not None) != ("train_model" in ck):
            raise InputError("--resume: registration.train.ema differs from the run's (a weight average is "
                             f"{'expected' if self.averaged is not None else 'not expected'} in last.pt)", self.out)
        if self.averaged is not None:
            self.model.load_state_dict(ck["train_model"])
            self.averaged.load_state_dict(ck["model"])
        else:
            self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.step = int(ck["step"])
        self.best = ck["best"].get("val") or None
        self.history = list(ck["extra"].get("history", []))
        self.init_info = ck["extra"].get("init") or None  # a resumed fine-tuning run keeps its init record
        self.rows = [r for r in _read_csv(self.out / "log.csv") if int(r["step"]) <= self.step]

    def save(self, path: Path, with_opt: bool) -> None:
        pcfg = self.pcfg
        models.save_checkpoint(path, net=self.net, net_cfg=self.ncfg,
                               pair_cfg=vars(pcfg) | {"object_size": list(pcfg.object_size), "image_fill": list(pcfg.image_fill)},
                               model=self.scored, optimizer=self.opt if with_opt else None, step=self.step,
                               train_model=self.model if with_opt and self.averaged is not None else None,
                               best={"val": self.best} if self.best else {},
                               extra={"history": self.history, "seed": int(self.seed), "data": str(self.data)}
                               | self.origin | ({"init": self.init_info} if self.init_info else {}))

    def validate(self) -> dict:
        """Validation metrics at the current step (appended to the history); a better
        result than the best so far (after step 0) is saved as ``best.pt``."""
        m, _ = evaluate_pairs(self.spec, self.scored, self.val_pairs, self.device)
        if self.scene_pairs:
            m |= {BOP_VAL + k: v for k, v in evaluate_pairs(self.spec, self.scored, self.scene_pairs, self.device)[0].items()}
        m["step"] = self.step
        self.history.append(m)
        # step 0 is a candidate only when it holds trained weights (--init): a fine-tuning run keeps
        # its start when no step validates better, so refining a trained metric cannot lose on validation
        if (self.step > 0 or self.init_info is not None) and _better(self.best, m, BOP_VAL if self.scene_pairs else ""):
            self.best = dict(m)
            self.save(self.out / models.BEST, with_opt=False)
        return m

    def fit(self, train_ds, progress: bool) -> None:
        """Train from the current step to ``iterations`` (batch ``s``: pairs ``s*B ...`` of ``train_ds``)."""
        import torch
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        iterations = int(self.tcfg["iterations"])
        B = int(self.tcfg["batch_size"])
        workers = int(self.tcfg["workers"])
        self.t_start = time.perf_counter()
        if not self.history:
            m0 = self.validate()  # the untrained network
            self.rows.append({"step": 0, "loss": None, "seconds": 0.0, **m0})
        loader = torch.utils.data.DataLoader(
            train_ds, batch_size=B, sampler=range(self.step * B, iterations * B), num_workers=workers,
            persistent_workers=False, prefetch_factor=2 if workers else None,
            generator=seeding.torch_generator(self.seed, "loader"),  # its workers' base seed: not from the global RNG
            worker_init_fn=_worker_quiet_sigterm if workers else None,
        )
        self.model.train()
        t_loop = time.perf_counter()
        bar = Progress(TextColumn(f"train {self.net}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                       TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                       disable=not progress, transient=False, console=Console(stderr=True))
        with bar:
            task = bar.add_task("train", total=iterations, completed=self.step, loss="-")
            for batch in loader:
                self._train_step(batch)
                bar.update(task, completed=self.step, loss=f"{self.losses[-1]:.3f}" if self.losses else "nan")
                self._after_step(iterations)
        self.loop_s = time.perf_counter() - t_loop

    def _train_step(self, batch: dict) -> None:
        """One optimizer step on ``batch`` (skipped, and counted, when the loss is not finite)."""
        loss = optimizer_step(self.spec, self.model, self.opt, batch, self.device,
                              seeding.torch_generator(self.seed, "step", self.step))
        if loss is None:
            self.skipped += 1
        else:
            self.losses.append(loss)
        self.step += 1
        if self.average is not None:
            self.average.update(self.step)
        self.steps_run += 1

    def _after_step(self, iterations: int) -> None:
        """The log row, validation and checkpoint due after the current step."""
        step, log_every = self.step, int(self.tcfg["log_every"])
        row = None
        if step % log_every == 0 or step == iterations:
            recent = self.losses[-log_every:]
            row = {"step": step, "loss": float(np.mean(recent)) if recent else None,
                   "seconds": time.perf_counter() - self.t_start}
        if step % int(self.tcfg["val_every"]) == 0 or step == iterations:
            m = self.validate()
            row = (row or {"step": step, "loss": None, "seconds": time.perf_counter() - self.t_start}) | m
        if row:
            self.rows.append(row)
        if step % int(self.tcfg["checkpoint_every"]) == 0 or step == iterations:
            self.save(self.last_path, with_opt=True)
            _write_csv(self.out / "log.csv", self.rows)

    def finish(self, sizes: dict, prov: dict) -> None:
        """The final checkpoints, ``log.csv``, ``metrics.json`` and ``learning_curve.png``."""
        import torch

        if self.best is None and self.history:
            self.best = dict(self.history[-1])
            self.save(self.out / models.BEST, with_opt=False)
        self.save(self.last_path, with_opt=True)
        _write_csv(self.out / "log.csv", self.rows)
        history = self.history
        summary = {
            "net": self.net,
            "data": str(self.data),
            "seed": int(self.seed),
            "steps": self.step,
            "steps_this_run": self.steps_run,
            "skipped_nonfinite": self.skipped,
            "seconds": time.perf_counter() - self.t_start,
            "iters_per_s": self.steps_run / self.loop_s if self.loop_s > 0 and self.steps_run else None,
            "threads": torch.get_num_threads(),
            **sizes,
            "init": self.init_info,
            "untrained": history[0] if history else None,
            "final": history[-1] if history else None,
            "best": self.best,
            "history": history,
            "network_name": network_name(self.net, self.ncfg),
            "parameters": int(sum(p.numel() for p in self.model.parameters())),
            **self.origin,
            "net_config": self.ncfg,
            "pair_config": vars(self.pcfg),
            "train_config": self.tcfg,
            "peak_rss_mb": peak_rss_mb(),
            "device": self.device,
            "provenance": prov,
        }
        write_json(self.out / "metrics.json", summary)
        learning_curve(history, self.out / "learning_curve.png", title=f"{self.net} on {Path(str(self.data)).name}")
