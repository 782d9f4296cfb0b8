"""argparse value types shared by the sub-commands (a module with a leading underscore: not a
sub-command itself)."""

from __future__ import annotations

import argparse

__all__ = ["positive_int", "seed"]


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: participants, walkers, steps, ...)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def seed(text: str) -> int:
    """A seed for ``numpy.random.default_rng`` and JAX keys: an integer in [0, 2**63)."""
    value = int(text)
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**63), got {value}")
    return value
