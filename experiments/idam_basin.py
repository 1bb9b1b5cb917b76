"""What stops IDAM on BOP poses: its convergence basin, measured.

Each target instance of a rendered BOP test split is registered from a start pose whose
rotation is the ground truth turned by ``angle`` degrees (a seeded random axis through the
model's centroid; the translation stays the true one). The method sees the model points
moved to that start pose and the observed cloud; its estimate composed with the start is
scored against the ground truth (rotation error, R@10deg). A method that registers from
any pose is flat in the angle; a local method falls off at the edge of its basin.
Rows: the trained IDAM, and ICP (the classical local method, `eval.icp` settings) as the
reference a learned refiner has to beat.

    python experiments/idam_basin.py --bop-root BOP --dataset lmo --run idam=RUNS/idam \\
        [--angles 0 5 10 20 45 90 180] [--max-instances 60] [--key idam_basin]

Writes the KEY section of docs/results_log.md and experiments/results/KEY.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, machine_line, md_table, save_json, write_section  # noqa: E402

from autosynth.bop import BopDataset  # noqa: E402
from autosynth.config import load_preset  # noqa: E402
from autosynth.eval.estimates import eval_config, method_kwargs  # noqa: E402
from autosynth.geometry.rotations import rotation_error_deg  # noqa: E402
from autosynth.registration.base import get_method  # noqa: E402
from autosynth.registration.learned.models import load_model  # noqa: E402


def start_pose(pose_gt: np.ndarray, centroid: np.ndarray, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """T_cam_from_model of the start: the ground truth composed with a turn of ``angle_deg``
    about a random axis through the model's centroid (model frame)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
    D[:3, 3] = centroid - D[:3, :3] @ centroid
    return pose_gt @ D


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop-root", required=True, type=Path)
    ap.add_argument("--dataset", default="lmo")
    ap.add_argument("--split", default="test")
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_FOLDER of a trained IDAM (or BPNet)")
    ap.add_argument("--angles", type=float, nargs="+", default=[0, 5, 10, 20, 45, 90, 180])
    ap.add_argument("--max-instances", type=int, default=60)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--key", default="idam_basin")
    ap.add_argument("--command", default=None, help="the command line to quote in the docs (default: this one)")
    args = ap.parse_args(argv)

    ecfg = eval_config(load_preset(args.preset))
    ds = BopDataset(args.bop_root, args.dataset, args.split)
    instances = []
    for s, im in ds.images():
        for g in ds.target_gts(s, im):
            if len(instances) < args.max_instances:
                instances.append(ds.instance(s, im, g))
    methods = {"icp": get_method("icp", **method_kwargs("icp", ecfg))}
    for item in args.run:
        name, _, path = item.partition("=")
        methods[name] = load_model(path)  # the checkpoint says which network it holds
    t0 = time.perf_counter()
    res: dict = {"machine": machine(), "dataset": args.dataset, "instances": len(instances), "angles": args.angles,
                 "runs": {k: Path(v).name for k, v in (i.partition("=")[::2] for i in args.run)}, "R@10deg": {}, "rot_median_deg": {}}
    for name, method in methods.items():
        rng = np.random.default_rng(args.seed)  # the same start poses for every method
        errs = {a: [] for a in args.angles}
        for inst in instances:
            c = inst.model_points.mean(axis=0)
            for a in args.angles:
                T0 = start_pose(inst.pose_gt, c, a, rng)
                src = inst.model_points @ T0[:3, :3].T + T0[:3, 3]
                r = method.register(src, inst.observed)
                T = r.pose @ T0
                errs[a].append(float(rotation_error_deg(T[:3, :3], inst.pose_gt[:3, :3])))
        res["R@10deg"][name] = {str(a): float(np.mean(np.asarray(e) < 10.0)) for a, e in errs.items()}
        res["rot_median_deg"][name] = {str(a): float(np.median(e)) for a, e in errs.items()}
        print(name, res["R@10deg"][name], flush=True)
    res["seconds"] = time.perf_counter() - t0
    rows = [[n] + [f"{res['R@10deg'][n][str(a)]:.2f} ({res['rot_median_deg'][n][str(a)]:.0f})" for a in args.angles]
            for n in methods]
    lines = ["## IDAM's convergence basin on BOP poses", "", f"Measured on {machine_line(res['machine'])}. Command:",
             "", "```", args.command or "python experiments/idam_basin.py " + " ".join(argv if argv is not None else sys.argv[1:]),
             "```",
             "", f"`{args.dataset}`, the first {len(instances)} target instances of the rendered test split; each "
             "cell: R@10deg (median rotation error, degrees) from a start turned by the column's angle about a "
             f"random axis (seed {args.seed}, the same starts for every row).", "",
             md_table(["method"] + [f"{a:g} deg" for a in args.angles], rows)]
    save_json(args.key, res)
    write_section(args.key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
