"""Registration training pairs, one module per job: `make` (one pair's geometry:
`PairConfig`, `Pair`, `make_pair`), `meshes` (the training meshes), `datasets` (torch
datasets), `bop_items` (instances of a BOP split as pairs) and `cache` (HDF5 file)."""
