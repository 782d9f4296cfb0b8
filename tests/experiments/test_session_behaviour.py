"""Session 5 of sec. 5.4 on the simulated head: the inhibition of return alone redirects the
gaze "to random directions at a constant rate".

The runs use the session protocol with a coarser map (2 x 4 degree cells, 8 distances) and
vision and audition off: with every level but the IoR uniform, the map cannot change a
decision, so only the loop, the IoR and the tie-break are exercised. The closed loop is
chaotic (one argmax decided otherwise changes the rest of the run), so the checks are of
properties with margins, on three seeds.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from impep.experiments.active_perception import (
    load_session,
    perception_config,
    run_active_session,
    simulated_rig,
)
from impep.models.hierarchy import ior_active_distance

GRID = {"n_distance": 8, "rho_min": 1.0, "rho_max": 2.5, "d_theta_deg": 2.0, "d_phi_deg": 4.0,
        "epsilon": 0.002}
SECONDS = 12.0
SEEDS = (0, 1, 2)


def _arc_deg(a, b) -> float:
    (t1, p1), (t2, p2) = (tuple(math.radians(v) for v in x) for x in (a, b))
    h = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin((t2 - t1) / 2) ** 2
    return math.degrees(2 * math.asin(math.sqrt(min(1.0, h))))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for seed in SEEDS:
        protocol = load_session("5", scenario="session-1", seconds=SECONDS, seed=seed,
                                grid=GRID, camera={"rate_hz": 7.5},
                                stages={"vision": False, "audition": False, "saliency": []})
        rig = simulated_rig(protocol)
        config = perception_config(protocol, calibration=None)
        folder = tmp_path_factory.mktemp(f"session5-seed{seed}") / "run"
        out[seed] = (protocol, run_active_session(protocol, rig, config, folder, seconds=SECONDS))
    return out


def _fixations(result):
    return [(f["theta_deg"], f["phi_deg"], f["onset"]) for f in result.fixations]


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_ior_only_looks_at_random_directions_over_the_reachable_field(runs, seed):
    protocol, result = runs[seed]
    fixations = _fixations(result)[1:]          # the first decision looks straight ahead
    pans = [f[0] for f in fixations]
    tilts = [f[1] for f in fixations]
    pan_low, pan_high = protocol.loop.pan_range_deg
    tilt_low, tilt_high = protocol.loop.tilt_range_deg
    assert len(fixations) >= 8
    # spread: both halves of the pan range, a wide pan span, and more than one tilt
    assert min(pans) < -20.0 and max(pans) > 20.0, pans
    assert max(pans) - min(pans) > 0.6 * (pan_high - pan_low), pans
    assert max(tilts) - min(tilts) > 0.3 * (tilt_high - tilt_low), tilts
    # directions are not a short cycle: most fixations land in a 20 x 8 degree bin of their own
    bins = Counter((int((p - pan_low) // 20), int((t - tilt_low) // 8)) for p, t, _ in fixations)
    assert len(bins) >= 0.5 * len(fixations), bins


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_ior_only_step_sizes_vary_and_leave_the_inhibited_neighbourhood(runs, seed):
    _, result = runs[seed]
    directions = [(f[0], f[1]) for f in _fixations(result)[1:]]
    steps = [_arc_deg(a, b) for a, b in zip(directions, directions[1:], strict=False)]
    # no single step size dominating (the old reading: every step exactly 18 degrees)
    sizes = Counter(round(s / 5.0) for s in steps)          # 5-degree bins
    assert sizes.most_common(1)[0][1] <= 0.4 * len(steps), sorted(steps)
    assert np.ptp(steps) > 30.0, sorted(steps)
    # no direction revisited while its IoR is active: R = (1/2)^d_IoR is above the clip
    # (the IoR still tells cells apart) nearer than log2(1 / clip) degrees to G^{t-1}; the
    # gaze lands on a cell centre of the neck frame, so one cell diagonal of margin
    margin = math.hypot(GRID["d_theta_deg"], GRID["d_phi_deg"])
    assert min(steps) >= ior_active_distance() - margin, sorted(steps)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_ior_only_shifts_at_a_constant_rate(runs, seed):
    _, result = runs[seed]
    decisions = [r for r in result.gaze if r["decision"]]
    assert decisions and all(r["command"] for r in decisions)   # every decision shifts
    onsets = np.array([f[2] for f in _fixations(result)])
    intervals = np.diff(onsets)
    # a fixation of 0.3 s plus a head movement that grows with the step: bounded intervals
    assert intervals.min() >= 0.3 - 1e-9 and intervals.max() <= 2.0, intervals
    # the same number of shifts in each third of the session (a constant rate, no stall)
    counts = np.histogram(onsets, bins=np.linspace(0.0, SECONDS, 4))[0]
    assert counts.min() >= 3 and counts.max() <= 2 * counts.min(), counts


@pytest.mark.slow
def test_ior_only_runs_differ_between_seeds_and_repeat_with_one(runs, tmp_path):
    sequences = {seed: [(f[0], f[1]) for f in _fixations(result)] for seed, (_, result)
                 in runs.items()}
    assert len({tuple(s[1:6]) for s in sequences.values()}) == len(SEEDS)
    protocol, _ = runs[0]
    again = run_active_session(protocol, simulated_rig(protocol),
                        perception_config(protocol, calibration=None), tmp_path / "run",
                        seconds=4.0)
    repeated = [(f[0], f[1]) for f in _fixations(again)]
    assert repeated[:-1] == sequences[0][:len(repeated) - 1]
