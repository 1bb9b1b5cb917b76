"""Paths the tests share: the repository root (its benchmarks/ and experiments/ scripts)."""

from pathlib import Path

#: the repository root (tests/support/ is two levels below it)
REPO = Path(__file__).resolve().parents[2]
