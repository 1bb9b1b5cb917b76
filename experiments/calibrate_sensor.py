"""Calibrate the depth-sensor model (`autosynth.geometry.sensor.NoiseModel`) on the real YCB-Video frame.

Reads ``data:ycbv/data/000001-{depth,label}.png``, ``000001-meta.mat`` and the objects'
``models/*/points.xyz`` from the shared data folder, measures the axial residual, the
dropout on edge and interior pixels, the depth quantisation and the label-mask error
(`experiments/sensor_calibration.py`), prints a table per object and pooled, and writes
``experiments/results/sensor_calibration.json`` with the recommended parameters under
``recommended``. Deterministic: every bootstrap draw comes from ``--seed``.

    python experiments/calibrate_sensor.py [--n-boot 400] [--seed 0]

Method and numbers: docs/sensor.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, save_json  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data:ycbv", help="YCB-Video folder holding data/ and models/ (data: = shared data)")
    ap.add_argument("--frame", default="000001")
    ap.add_argument("--n-boot", type=int, default=400, help="bootstrap draws per interval")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="sensor_calibration", help="name of the JSON in experiments/results/")
    args = ap.parse_args()

    from sensor_calibration import TABLE_HEADER, calibrate_ycbv, table_rows

    from autosynth.paths import resolve_data_path

    t0 = time.perf_counter()
    stats = calibrate_ycbv(resolve_data_path(args.data), args.frame, n_boot=args.n_boot, seed=args.seed)
    stats["method"]["command"] = f"python experiments/calibrate_sensor.py --n-boot {args.n_boot} --seed {args.seed}"
    stats["method"]["seconds"] = round(time.perf_counter() - t0, 1)
    print(md_table(TABLE_HEADER, table_rows(stats)))
    print()
    rec = stats["recommended"]
    rows = []
    for key in ("noise_std_mm", "edge_dropout", "dropout", "depth_scale", "mask_error_px", "bias_mm"):
        r = rec[key]
        interval = r["ci95"]
        rows.append([key, f"{r['value']:.4g}", f"[{interval[0]:.4g}, {interval[1]:.4g}]"])
    print(md_table(["parameter", "value", "95% interval"], rows))
    n = rec["noise_std_mm"]
    print(f"\nnoise_std_mm lower bound (local-plane residual): {n['lower_bound']:.3g} mm at 1 m; at the GT pose "
          f"{n['at_gt_pose']:.3g}; measured at z in [{n['measured_at_z_m'][0]:.3f}, {n['measured_at_z_m'][1]:.3f}] m")
    d = rec["depth_scale"]
    if d["disparity_step_c_per_m"] is not None:
        print(f"disparity step c = {d['disparity_step_c_per_m'] * 1e3:.3f} mm/m^2 (step c z^2: "
              f"{d['disparity_step_mm_at_object_depth']:.2f} mm at the objects' {d['object_depth_m']:.3f} m)")
    path = save_json(args.out, stats)
    print(f"wrote {path} ({stats['method']['seconds']} s)")


if __name__ == "__main__":
    main()
