"""The "fitted level at its cap" report of ``impep fit hierarchy`` (analysis.gaze.levels_at_cap):
a level whose fixated cells sit at its clip is pulled by the capped value only."""

from __future__ import annotations

import numpy as np
import pytest

from impep.analysis.gaze import AT_CAP_SHARE, GazeSequence, fit_hierarchy, levels_at_cap
from impep.models.hierarchy import CLIP

GRID = (2, 6, 4)


def _sequence(rng, fixated_q: float) -> GazeSequence:
    n = 24
    U = rng.uniform(0.1, 0.9, (n, *GRID)).astype(np.float32)
    Q = rng.uniform(0.0, 0.3, (n, *GRID)).astype(np.float32)
    cells = rng.integers(0, int(np.prod(GRID)), n)
    flat = Q.reshape(n, -1)
    flat[np.arange(n), cells] = fixated_q         # the fixated cells' auditory saliency
    R = np.ones((n, *GRID), np.float32)
    return GazeSequence(U=U, Q={"auditory": Q}, R=R, cells=cells, subject="01", trial="1")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_level_fitted_on_clipped_values_is_reported_at_its_cap(seed):
    rng = np.random.default_rng(seed)
    saturated = _sequence(rng, 1.0)                # Q = 1: clipped to 1 - 1e-6, the cap
    fit = fit_hierarchy(saturated, ["auditory"], n_steps=40, n_walkers=6, seed=seed,
                        pointwise=False)
    report = levels_at_cap(fit, saturated)
    auditory = report["auditory"]
    assert auditory["at_cap"] and auditory["share"] == 1.0 and auditory["clip"] == CLIP
    assert auditory["cap_nats"] == pytest.approx(fit.params().cap_nats("auditory"), abs=1e-3)
    # the same parameters on fixations of interior values: not at the cap
    interior = levels_at_cap(fit, _sequence(rng, 0.7))["auditory"]
    assert not interior["at_cap"] and interior["share"] == 0.0
    assert 0.0 < AT_CAP_SHARE <= 1.0
