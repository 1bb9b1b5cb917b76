"""Learned registration: the network registry, checkpoints and `Registrar` (`models`),
BPNet (`bpnet`), IDAM (`idam`) and their training loop (`train`)."""
