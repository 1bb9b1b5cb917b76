"""Register real LM-O model views with a seeded BPNet registrar; print one SHA-256 of the poses.

``python -m tests.support.thread_poses THREADS`` (run with ``OMP_NUM_THREADS=THREADS`` too):
the thread-count reproducibility test compares the digests of two such processes.
"""

from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from autosynth.geometry.meshio import load_object
from autosynth.paths import shared_data_dir
from autosynth.registration.learned import bpnet, models


def main(threads: int) -> str:
    torch.set_num_threads(threads)
    cfg = models.net_config("bpnet", {"k": 10, "widths": [16, 16, 32, 32], "embedding": 32, "heads": 2, "ff": 64,
                                      "features": "fpfh_dense", "fpfh_radius": [0.12, 0.3], "pose": "ransac",
                                      "icp_refine": True})
    net = models.init_weights(bpnet.build(cfg), 7)
    with torch.no_grad():
        net.gain.fill_(0.7)  # the learned path contributes, as in a trained network
    digest = hashlib.sha256()
    with tempfile.TemporaryDirectory() as tmp:
        ck = Path(tmp) / "net.pt"
        models.save_checkpoint(ck, net="bpnet", net_cfg=cfg,
                               pair_cfg={"source_points": 256, "target_points": 192, "voxel": 0.08}, model=net)
        reg = models.load_registrar(ck, expect="bpnet", device="cpu")
        for i, name in enumerate(["obj_000001.ply", "obj_000006.ply", "obj_000009.ply"]):
            obj = load_object(shared_data_dir() / "bop_lmo" / "models" / name, normalise=False)
            pts = np.asarray(trimesh.sample.sample_surface(obj.mesh, 4000, seed=i)[0]) / 1000.0
            rng = np.random.default_rng(i)
            source = pts[rng.choice(len(pts), 1024, replace=False)]
            R = Rotation.random(random_state=i).as_matrix()
            seen = pts[pts[:, 2] > np.median(pts[:, 2])]
            target = (seen[rng.choice(len(seen), 900, replace=False)] @ R.T + [0.05, -0.02, 0.6]
                      + rng.normal(0, 0.001, (900, 3)))
            digest.update(reg.register(source, target).pose.tobytes())
    return digest.hexdigest()


if __name__ == "__main__":
    print(main(int(sys.argv[1])))
