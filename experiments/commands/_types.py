"""argparse value types shared by the sub-commands (a module with a leading underscore: not a
sub-command itself)."""

from __future__ import annotations

import argparse

__all__ = ["dataset_folder", "positive_int", "seed"]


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


def dataset_folder(text: str) -> str:
    """A dataset folder named by the user: refused when empty (``--data ''`` would otherwise be
    the current folder, and a dataset would be written wherever the command was started)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a folder (such as data), got an empty path")
    return text
