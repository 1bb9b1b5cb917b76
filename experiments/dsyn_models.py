"""D_syn as a BOP ``models/`` folder, so that `autosynth render-bop` can render its shapes
into BOP scenes exactly as the evaluation scenes are rendered (the ladder's
``searched_scenes`` row: does D_syn lose its value in the pair maker or in its shapes?).

    python experiments/dsyn_models.py D.h5 OUT [--num-shapes 256] [--seed 0]
    autosynth render-bop --models OUT/models --dataset dsyn --split train --scenes 64 \\
        --images-per-scene 4 --seed 9300 --out BOP --preset cpu --set eval.render.objects_per_scene=4
    autosynth train bpnet --data bop:BOP/dsyn/train --preset cpu --out RUN

The shapes are rebuilt from the dataset's specs as `autosynth train` rebuilds them
(`load_training_meshes`: unit sphere), written as PLY under OUT/meshes, and turned into
OUT/models by `render_bop.models_from_meshes` (millimetres, diameters drawn in
``MESH_DIAMETER_M``, ``models_info.json``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from autosynth.eval.render_bop import models_from_meshes
from autosynth.registration.pairs.meshes import load_training_meshes


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="D.h5 written by autosynth generate (or a mesh folder / POLICY.json)")
    ap.add_argument("out", type=Path)
    ap.add_argument("--num-shapes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0, help="diameters (and shapes of a POLICY.json)")
    args = ap.parse_args(argv)
    meshes = load_training_meshes(args.data, args.num_shapes, args.seed)
    mesh_dir = args.out / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    for i, m in enumerate(meshes):
        m.export(mesh_dir / f"shape_{i:04d}.ply")
    models = models_from_meshes(mesh_dir, args.out / "models", seed=args.seed)
    print(f"wrote {models} ({len(meshes)} models)")


if __name__ == "__main__":
    main()
