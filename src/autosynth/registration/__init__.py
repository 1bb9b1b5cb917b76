"""Registration: training pairs, learned networks (BPNet, IDAM) and classical baselines.

Every method, learned or classical, implements `Registrar` from `base` and returns a
`RegistrationResult`; `get_method("icp")`, `get_method("bpnet:RUN_OR_CKPT")` build one
by name from the registry.
"""

from .base import Registrar, RegistrationResult, available_methods, get_method, register_method

__all__ = ["RegistrationResult", "Registrar", "available_methods", "get_method", "register_method"]
