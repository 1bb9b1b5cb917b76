"""Registration training pairs (see `make` for how a pair is made)."""
