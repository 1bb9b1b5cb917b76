"""Synthetic datasets D_syn(P): policy -> shape specs -> meshes / point clouds -> HDF5.

One module per step:

* `autosynth.synth.spec`: draw a shape's spec (every random parameter) from a policy;
* `autosynth.synth.mesh`: the mesh path (truncate, transform, union, normalise);
* `autosynth.synth.points`: the point path (area-uniform points without a mesh);
* `autosynth.synth.generate`: D_syn(P), shape ``i`` from stream ``seeding.rng(seed, i)``,
  in one or several processes (byte-identical for any number);
* `autosynth.synth.hdf5`: D_syn files (write, read, validate).

The names below are the package's interface; import them from ``autosynth.synth``.
"""

from __future__ import annotations

from .generate import SynthData, generate_dataset, generate_meshes, generate_points
from .hdf5 import DATASET_FORMAT, Dataset, read_dataset, write_dataset, write_generated
from .mesh import build_mesh, sample_points_mesh
from .points import sample_points
from .spec import SPEC_VERSION, check_spec, sample_shape_spec

__all__ = [
    "DATASET_FORMAT", "SPEC_VERSION", "Dataset", "SynthData", "build_mesh", "check_spec", "generate_dataset",
    "generate_meshes", "generate_points", "read_dataset", "sample_points", "sample_points_mesh",
    "sample_shape_spec", "write_dataset", "write_generated",
]
