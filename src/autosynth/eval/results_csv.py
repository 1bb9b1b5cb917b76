"""BOP'19 results CSV: ``scene_id,im_id,obj_id,score,R,t,time``.

``R`` is 9 space-separated numbers (row-major 3x3 ``R_m2c``), ``t`` 3 space-separated
numbers in **millimetres**, ``time`` the seconds spent on the whole image (the same for
every estimate of that image; -1 when unknown). This is the file the official BOP
toolkit and the BOP website accept. Inside the library poses are 4x4, metres.

The toolkit's rules this module follows (``bop_toolkit`` is not installable here; the
rules are those of its ``inout.load_bop_results`` / ``eval_bop19_pose.py`` /
``eval_calc_scores.py``): the file is named ``METHOD_DATASET-SPLIT.csv`` (or
``METHOD_DATASET-SPLIT-TYPE.csv`` for a split folder ``SPLIT_TYPE`` such as
``test_primesense``), split at the one ``_`` into the method and the dataset part, the
dataset part at ``-``; so METHOD has no ``_`` and DATASET neither ``_`` nor ``-``
(`results_file_name`). Line 1 is the header (a UTF-8 byte-order mark before it is
accepted, as Python's ``csv`` in the toolkit accepts it); every other line splits at ``,``
into 7 fields; unless some ``time`` is negative (unknown), the times of all estimates of
one image agree to 1 ms (the toolkit refuses the file otherwise, and so does
`read_results_csv`). A row whose ``R``, ``t`` or
``score`` is not finite (published files write ``nan nan nan`` as ``t`` for a failed
estimate) is a failed estimate: the toolkit's errors of it are infinite, so it matches no
ground truth and is scored as a miss; `read_results_csv` leaves it out and warns once
with the count and the first line. Rows of objects the dataset does not have are
reported by `autosynth.eval.evaluate` (one warning, the count and the first line).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from ..bop import rotation_from_file
from ..errors import InputError
from ..io import atomic_path

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclasses.dataclass
class Estimate:
    """One pose estimate: ``pose`` 4x4 T_cam_from_model (metres), ``time`` seconds/image.

    ``gt_id`` is the annotated instance the estimate was made for (known for the
    registration methods run here; None for estimates read from a CSV).
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    pose: np.ndarray
    time: float = -1.0
    gt_id: int | None = None
    seconds: float = float("nan")
    failed: bool = False
    line: int | None = None  # line of the results CSV it was read from


def results_file_name(method: str, dataset: str, split: str) -> str:
    """``METHOD_DATASET-SPLIT.csv`` that the BOP toolkit parses back into these three.

    ``_`` separates the method from the rest and ``-`` the dataset from the split, so:
    METHOD keeps letters, digits and ``-`` (anything else becomes ``-``: a checkpoint
    folder ``bpnet_searched`` gives ``bpnet-searched``); DATASET keeps letters and digits
    (BOP's names: lm, lmo, tudl, ycbv, ...); a split folder ``test_primesense`` is the
    toolkit's split ``test`` of type ``primesense``: ``test-primesense``.
    """
    m = re.sub(r"[^A-Za-z0-9-]+", "-", method).strip("-") or "method"
    d = re.sub(r"[^A-Za-z0-9]+", "", dataset) or "dataset"
    sp = "-".join(p for p in re.split(r"[^A-Za-z0-9]+", split) if p) or "test"
    return f"{m}_{d}-{sp}.csv"


def _image_times(estimates: list[Estimate]) -> dict[tuple[int, int], float]:
    """Per image, the one ``time`` of its estimates; -1 (unknown) where they disagree."""
    seen: dict[tuple[int, int], set[float]] = {}
    for e in estimates:
        seen.setdefault((e.scene_id, e.im_id), set()).add(float(e.time))
    return {k: (v.pop() if len(v) == 1 and all(math.isfinite(x) for x in v) else -1.0) for k, v in seen.items()}


def write_results_csv(path: str | os.PathLike, estimates: list[Estimate]) -> Path:
    """Atomically write estimates as a BOP'19 CSV (t converted to mm).

    ``time`` is written per image: the estimates' common time, or -1 (unknown) where the
    estimates of one image disagree (the BOP toolkit refuses a file whose times differ
    within an image; that can only come from a results CSV read with ``file:``).
    """
    times = _image_times(estimates)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(HEADER)
    for e in estimates:
        R = " ".join(f"{x:.9g}" for x in e.pose[:3, :3].reshape(-1))
        t = " ".join(f"{x * 1000.0:.6f}" for x in e.pose[:3, 3])
        w.writerow([e.scene_id, e.im_id, e.obj_id, f"{e.score:.6g}", R, t, f"{times[(e.scene_id, e.im_id)]:.6f}"])
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())
    return Path(path)


#: per-image ``time`` values of a results CSV may differ by this much (seconds), as in the toolkit
TIME_TOL = 1e-3


def read_results_csv(path: str | os.PathLike) -> list[Estimate]:
    """Parse a BOP'19 results CSV; `InputError` naming the file and line when malformed.

    Follows the toolkit's rules (module docstring): a byte-order mark is accepted; rows
    with a non-finite ``R``, ``t`` or ``score`` are failed estimates, left out (scored as
    misses) with one warning giving their count and first line; ``time`` values of one
    image that differ by more than `TIME_TOL` are an error naming both lines (unless some
    time in the file is negative: then no time is known, as in the toolkit).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("results CSV not found", p)
    try:
        text = p.read_text(encoding="utf-8-sig")  # a leading byte-order mark is not part of the header
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read results CSV: {e}", p) from None
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as e:
        raise InputError(f"malformed results CSV: {e}", p) from None
    if not rows or [c.strip() for c in rows[0]] != HEADER:
        raise InputError(f"results CSV must start with the header {','.join(HEADER)}", p)
    out = []
    failed: list[int] = []
    all_times: list[tuple[int, int, float, int]] = []
    for i, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 7:
            raise InputError(f"line {i}: expected 7 fields, got {len(row)}", p)
        try:
            sid, iid, oid = int(row[0]), int(row[1]), int(row[2])
            score = float(row[3])
            R = np.array([float(x) for x in row[4].split()], dtype=np.float64)
            t = np.array([float(x) for x in row[5].split()], dtype=np.float64)
            tm = float(row[6])
        except ValueError as e:
            raise InputError(f"line {i}: {e}", p) from None
        if R.size != 9 or t.size != 3:
            raise InputError(f"line {i}: R needs 9 numbers and t 3, got {R.size} and {t.size}", p)
        all_times.append((sid, iid, tm, i))
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(score)):
            failed.append(i)  # a failed estimate: scored as a miss
            continue
        R = rotation_from_file(R, f"line {i}: R", p)  # rounded as BOP files are: projected onto SO(3)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t / 1000.0
        out.append(Estimate(sid, iid, oid, score, T, tm, line=i))
    if all(tm >= 0 for *_, tm, _ in all_times):  # the toolkit's rule: checked unless some time is unknown (< 0)
        times: dict[tuple[int, int], tuple[float, int]] = {}
        for sid, iid, tm, i in all_times:
            seen = times.setdefault((sid, iid), (tm, i))
            if abs(seen[0] - tm) > TIME_TOL:
                raise InputError(f"line {i}: time {tm:g} differs from {seen[0]:g} on line {seen[1]} for scene {sid}, "
                                 f"image {iid}; a BOP'19 results file gives one time per image (the BOP toolkit "
                                 f"refuses it too)", p)
    if failed:
        warnings.warn(f"{p}: {len(failed)} row(s) with non-finite R, t or score (failed estimates, first on line "
                      f"{failed[0]}) are scored as misses", stacklevel=2)
    return out
