"""Shared fixtures of the analysis tests: one small simulated study, made once per session."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def context_study(tmp_path_factory):
    """Three simulated subjects through the pre-run and the visual-on-auditory context
    experiment (sec. 3.2.2), written by the real runner into a BIDS dataset."""
    from impep.experiments.runner import run_study

    root = tmp_path_factory.mktemp("study")
    run_study("context-visual-on-auditory", dataset_root=root, n_participants=3, seed=11)
    return root
