"""Running: registration methods on the target instances of a BOP split.

A method is given by its spec (``icp``, ``fgr``, ``ransac``, ``bpnet:CKPT``, ``idam:CKPT``,
any registered name); ``file:POSES.csv`` (a BOP'19 results CSV) is read, not run. Source
= points sampled on the model (metres, model frame), target = the observed cloud
(metres, camera frame); the estimate is T_cam_from_model.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from ..bop import Instance
from ..errors import InputError
from ..registration.base import get_method
from .results_csv import Estimate


def method_label(spec: str) -> str:
    """Short label of a method spec (``bpnet:runs/a/models/x_y`` -> ``bpnet-x-y``).

    Letters, digits and ``-`` only: it is the METHOD of the BOP'19 results file name
    ``METHOD_DATASET-SPLIT.csv``, where an ``_`` (or anything the toolkit splits at) would
    break the toolkit's parsing (`results_csv.results_file_name`).

    The label is ``NAME-STEM``: the method name, ``-``, then the last path component of
    the argument without a ``.pt``/``.pth``/``.ckpt``/``.csv`` suffix, with every run of
    other characters replaced by one ``-``. When the stem already names the method (the
    label would begin ``NAME-NAME`` followed by ``-`` or its end, as for the pipeline's
    run folders ``bpnet-searched`` and ``idam-searched``) the doubled name is written
    once: ``bpnet:runs/demo/models/bpnet-searched`` -> ``bpnet-searched``, not
    ``bpnet-bpnet-searched``. Every other spec keeps the label it always had
    (``idam:runs/bpnet-searched`` -> ``idam-bpnet-searched``, ``bpnet:runs/bpnetx`` ->
    ``bpnet-bpnetx``), so result files keyed by those labels keep their keys. Two specs
    whose labels coincide (``bpnet:a/searched`` and ``bpnet:b/bpnet-searched``) are
    refused together by `autosynth.eval.evaluate`, which needs distinct labels.
    """
    name, _, arg = spec.partition(":")
    if arg:
        stem = Path(arg.rstrip("/")).name
        stem = re.sub(r"\.(pt|pth|ckpt|csv)$", "", stem)
        name = f"{name}-{stem}"
    label = re.sub(r"[^A-Za-z0-9-]+", "-", name).strip("-") or "method"
    head = re.sub(r"[^A-Za-z0-9-]+", "-", spec.partition(":")[0]).strip("-")
    doubled = f"{head}-{head}"
    if arg and head and label.startswith(doubled) and label[len(doubled):][:1] in ("", "-"):
        label = label[len(head) + 1:]
    return label


def eval_config(config: dict | None) -> dict:
    """The ``eval`` section of a preset dict (empty when absent)."""
    cfg = dict((config or {}).get("eval", {}) or {})
    return cfg


def method_kwargs(spec: str, ecfg: dict) -> dict:
    """The keyword arguments ``eval.<method>`` of a method spec (empty when absent)."""
    name = spec.partition(":")[0]
    kw = ecfg.get(name)
    return dict(kw) if isinstance(kw, dict) else {}


@dataclass(frozen=True)
class Skipped:
    """A target instance a method made no estimate for, and why."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    reason: str

    def describe(self) -> str:
        return f"scene {self.scene_id} image {self.im_id} object {self.obj_id} (gt {self.gt_id}): {self.reason}"


class Registered(NamedTuple):
    """What `run_registration` returns: the estimates, and the instances without one."""

    estimates: list[Estimate]
    skipped: list[Skipped]


#: how many skipped instances a warning lists by name (the count is always given)
WARN_LIST = 10


def run_registration(spec: str, instances: Sequence[Instance], kwargs: dict | None = None,
                     on_step: Callable[[], None] | None = None) -> Registered:
    """Register every instance; one estimate each, except where the input cannot be registered.

    An instance with fewer than 3 observed points, or whose clouds the method refuses
    (it raises `InputError`, e.g. a degenerate cloud), gets no estimate: it is listed in
    ``skipped`` with the reason, and a warning names the skipped instances.
    """

    method = get_method(spec, **(kwargs or {}))
    out: list[Estimate] = []
    skipped: list[Skipped] = []
    for inst in instances:
        key = (inst.scene_id, inst.im_id, inst.obj_id, inst.gt_id)
        if len(inst.observed) < 3:
            skipped.append(Skipped(*key, f"{len(inst.observed)} observed points, at least 3 needed"))
        else:
            try:
                r = method.register(inst.model_points, inst.observed)
                out.append(Estimate(inst.scene_id, inst.im_id, inst.obj_id, float(r.score), r.pose,
                                    gt_id=inst.gt_id, seconds=float(r.seconds), failed=bool(r.failed)))
            except InputError as e:  # the method refused this input (degenerate cloud)
                skipped.append(Skipped(*key, f"{spec} refused the input: {e}"))
        if on_step:
            on_step()
    per_image: dict[tuple[int, int], float] = {}
    for e in out:
        per_image[(e.scene_id, e.im_id)] = per_image.get((e.scene_id, e.im_id), 0.0) + e.seconds
    for e in out:
        e.time = per_image[(e.scene_id, e.im_id)]
    if skipped:
        listed = "; ".join(s.describe() for s in skipped[:WARN_LIST])
        more = f"; and {len(skipped) - WARN_LIST} more" if len(skipped) > WARN_LIST else ""
        warnings.warn(f"{spec}: no estimate for {len(skipped)} of {len(instances)} instances "
                      f"(scored as not found): {listed}{more}", stacklevel=2)
    return Registered(out, skipped)
