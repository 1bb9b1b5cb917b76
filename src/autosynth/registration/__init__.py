"""Registration: training pairs, learned networks (BPNet, IDAM) and classical baselines.

Layout: `base` (the one interface and the method registry), `learned/` (networks,
checkpoints, training), `baselines/` (ICP/FGR/RANSAC, TEASER++, Super4PCS, PPF and their
shared kernels in `baselines.features`), `pairs/` (training data), `sampling`
(resampling shared by pairs and the learned `Registrar`), `svd` (weighted Procrustes).

Every method, learned or classical, implements `Registrar` from `base` and returns a
`RegistrationResult`; `get_method("icp")`, `get_method("bpnet:RUN_OR_CKPT")` build one
by name from the registry.
"""

from .base import Registrar, RegistrationResult, available_methods, get_method, register_method

__all__ = ["RegistrationResult", "Registrar", "available_methods", "get_method", "register_method"]
