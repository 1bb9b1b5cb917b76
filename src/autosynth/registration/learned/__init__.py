"""Learned registration: the network registry, checkpoints and `Registrar` (`models`),
BPNet (`bpnet`, with its Match-Normalised DGCNN in `matchnorm`), the FPFH metric
(`fpfh_metric`), the pose heads of both (`poses`), IDAM (`idam`), their point descriptors
(`descriptors`) and their training loop (`train`)."""
