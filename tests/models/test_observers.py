"""Simulated observers of ch. 3: response processes, thesis effects, likelihoods, populations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats
from scipy.optimize import minimize_scalar
from scipy.special import expit

from impep.models.errors import ConfigError, DataError
from impep.models.observers import (
    DIRECTIONS,
    INITIAL_PERCEPT_PROBABILITY,
    AudioVisualDirectionObserver,
    AudioVisualDirectionParams,
    BistableCoherenceObserver,
    BistableCoherenceParams,
    Interval,
    ObserverTrial,
    PopulationDistribution,
    audio_visual_congruence,
    coherence_log_odds,
    ild_rate,
    orientation_features,
)
from impep.models.observers._direction import _chain_loglik

THETA0 = math.atan2(28.0, 36.0)  # the thesis rig: loudspeakers 56 cm apart at 36 cm


def tangent_law_ild(phi):
    """ILD of eq. 3.1 with g_l + g_r = 1 (written out here, independently of stimuli.audio)."""
    x = np.tan(phi) / np.tan(THETA0)
    return 20 * np.log10((1 + x) / (1 - x))


def alternating_ild(first: str, duration=30.0, step=0.05):
    t = np.arange(0.0, duration + step / 2, step)
    phase = np.mod(t, 10.0)
    tri = np.where(phase < 5.0, phase, 10.0 - phase) * 2.0  # 0..10 deg
    azimuth = 5.0 - tri if first == "lr" else tri - 5.0      # lr: starts left, moves right
    return t, tangent_law_ild(np.radians(azimuth))


def one_direction_ild(direction: str, duration=30.0, step=0.05):
    t = np.arange(0.0, duration + step / 2, step)
    azimuth = 10.0 - 2.0 * np.mod(t, 10.0)
    if direction == "rl":
        azimuth = -azimuth
    return t, tangent_law_ild(np.radians(azimuth))


def percent(timeline, state):
    return 100 * sum(i.end_s - i.start_s for i in timeline if i.state == state) / 30.0


def check_timeline(timeline, duration=30.0):
    assert timeline[0].start_s == 0.0
    assert timeline[-1].end_s == pytest.approx(duration)
    for a, b in zip(timeline, timeline[1:], strict=False):
        assert a.end_s == b.start_s and a.state != b.state
    assert all(i.end_s > i.start_s and i.state in ("A", "B", "none") for i in timeline)


# ------------------------------------------------------------------------------------------
# stimulus features and the coherence log-odds


def test_orientation_features_by_hand():
    assert orientation_features((0, 0)) == (0.0, 0.0)
    assert orientation_features((-23, 23)) == (46.0, 0.0)
    assert orientation_features((-90, 90)) == (180.0, 0.0)
    assert orientation_features((-23, 45)) == (68.0, 11.0)
    assert orientation_features((-45, -23)) == (22.0, 34.0)


def test_coherence_log_odds_by_hand():
    p = BistableCoherenceParams()
    trial = lambda o, d, k="aperture": ObserverTrial(orientation_deg=o, visual_direction=d,  # noqa: E731
                                                     stimulus_kind=k)
    # eta = 2.0 - 2.5 sep/90 - 5 asym/90 + 0.5 [horizontal] + 0.4 [right, aperture]
    assert coherence_log_odds(p, trial((0, 0), "left")) == pytest.approx(2.5)
    assert coherence_log_odds(p, trial((-45, 45), "left")) == pytest.approx(0.0)
    assert coherence_log_odds(p, trial((-45, 45), "right")) == pytest.approx(0.4)
    assert coherence_log_odds(p, trial((-45, 45), "up")) == pytest.approx(-0.5)
    assert coherence_log_odds(p, trial((-45, 45), "down")) == pytest.approx(-0.5)
    assert coherence_log_odds(p, trial((-68, -45), "left")) == pytest.approx(
        2.5 - 2.5 * 23 / 90 - 5 * 56.5 / 90)
    # right > left only for discontinuous cues (sec. 3.3): plaids have no right-left asymmetry
    assert coherence_log_odds(p, trial((-45, 45), "right", "plaid")) == pytest.approx(
        coherence_log_odds(p, trial((-45, 45), "left", "plaid")))
    with pytest.raises(ConfigError):
        coherence_log_odds(p, ObserverTrial(report="audio_direction"))


def test_documented_coherent_shares_of_the_defaults():
    """The docstring said +-90 deg gives 12 % coherent for leftward motion;
    eta = 2 - 2.5 * 180 / 90 + 0.5 = -2.5 gives 7.6 % (and 0 deg: eta = 2.5, 92.4 %)."""
    p = BistableCoherenceParams()

    def percent(orientation):
        trial = ObserverTrial(orientation_deg=orientation, visual_direction="left")
        return 100 * expit(coherence_log_odds(p, trial))

    assert percent((0, 0)) == pytest.approx(92.4, abs=0.05)
    assert percent((-90, 90)) == pytest.approx(7.6, abs=0.05)
    doc = BistableCoherenceParams.__doc__
    assert "+-90 deg: 8 %" in doc and "12 %" not in doc


def test_overlapping_or_nan_time_lines_are_refused_by_the_likelihoods():
    """_coded_intervals concatenated loose input without sorting or checks."""
    visual = ObserverTrial(orientation_deg=(-45, 45), visual_direction="left", duration_s=10)
    params = BistableCoherenceParams()
    ordered = [(0.0, 1.0, "none"), (1.0, 6.0, "A"), (6.0, 10.0, "B")]
    shuffled = [ordered[2], ordered[0], ordered[1]]
    assert BistableCoherenceObserver.loglik(params, [visual], [shuffled]) == pytest.approx(
        BistableCoherenceObserver.loglik(params, [visual], [ordered]), rel=1e-12)
    bad = {"overlap": [(0.0, 6.0, "A"), (5.0, 10.0, "B")],
           "duplicate": [(0.0, 6.0, "A"), (0.0, 6.0, "A")],
           "finite": [(0.0, math.nan, "A")]}
    audio = ObserverTrial(report="audio_direction", duration_s=10,
                          audio_times_s=np.array([0.0, 10.0]),
                          audio_ild_db=np.array([0.0, 5.0]))
    for word, line in bad.items():
        with pytest.raises(DataError, match="overlap" if word != "finite" else "finite"):
            BistableCoherenceObserver.loglik(params, [visual], [line])
        with pytest.raises(DataError, match="overlap" if word != "finite" else "finite"):
            AudioVisualDirectionObserver.loglik(AudioVisualDirectionParams(), [audio], [line])


def test_thesis_ordering_of_conditions():
    """Fig. 3.1b: coherence falls with angular separation; -68/-45 lower than its separation
    predicts; sec. 3.3: right > left > up = down."""
    p = BistableCoherenceParams()
    eta = {o: coherence_log_odds(p, ObserverTrial(orientation_deg=o, visual_direction="left"))
           for o in [(0, 0), (-23, 23), (-45, 45), (-68, 68), (-90, 90)]}
    values = list(eta.values())
    assert all(a > b for a, b in zip(values, values[1:], strict=False))
    asym = coherence_log_odds(p, ObserverTrial(orientation_deg=(-68, -45), visual_direction="left"))
    assert asym < eta[(-23, 23)]  # separation 23 deg, yet less coherent than +-23 (46 deg)
    by_dir = {d: coherence_log_odds(p, ObserverTrial(orientation_deg=(-45, 45),
                                                     visual_direction=d)) for d in DIRECTIONS}
    assert by_dir["right"] > by_dir["left"] > by_dir["up"] == by_dir["down"]


def test_observer_trial_validation():
    with pytest.raises(ConfigError, match="orientation_deg"):
        ObserverTrial(orientation_deg=(-100, 45), visual_direction="left")
    with pytest.raises(ConfigError, match="visual_direction"):
        ObserverTrial(orientation_deg=(-45, 45), visual_direction="diagonal")
    with pytest.raises(ConfigError, match="both be given"):
        ObserverTrial(orientation_deg=(-45, 45))
    with pytest.raises(ConfigError, match="needs a visual stimulus"):
        ObserverTrial(report="visual_coherence")
    with pytest.raises(ConfigError, match="strictly increasing"):
        ObserverTrial(report="audio_direction", audio_times_s=np.array([0.0, 1.0, 1.0]),
                      audio_ild_db=np.zeros(3))
    with pytest.raises(ConfigError, match="duration_s"):
        ObserverTrial(duration_s=0.0, orientation_deg=(0, 0), visual_direction="up")


def test_ild_rate_and_jumps():
    t, ild = one_direction_ild("lr")
    trial = ObserverTrial(report="audio_direction", audio_times_s=t, audio_ild_db=ild)
    rates = ild_rate(trial, np.arange(0.0, 30.0, 0.01))
    # left-to-right motion: the ILD (positive = louder left) decreases all the time, the
    # restarts at 10 s and 20 s are jumps, not motion
    assert np.all(rates < 0)
    slope = np.gradient(tangent_law_ild(np.radians(np.array([-0.01, 0.01]))))[0] / 0.02
    assert ild_rate(trial, 5.0) == pytest.approx(-2.0 * slope, rel=1e-3)  # 2 deg/s at 0 deg
    assert ild_rate(trial, 40.0) == 0.0
    assert audio_visual_congruence(ObserverTrial(
        report="audio_direction", orientation_deg=(-45, 45), visual_direction="right",
        audio_times_s=t, audio_ild_db=ild)) == pytest.approx(1.0, abs=0.01)
    t2, ild2 = alternating_ild("lr")
    assert audio_visual_congruence(ObserverTrial(
        report="audio_direction", orientation_deg=(-45, 45), visual_direction="right",
        audio_times_s=t2, audio_ild_db=ild2)) == pytest.approx(0.0, abs=0.01)


# ------------------------------------------------------------------------------------------
# bistable coherence observer


def test_bistable_simulation_is_a_valid_seeded_timeline():
    observer = BistableCoherenceObserver()
    trial = ObserverTrial(orientation_deg=(-45, 45), visual_direction="right")
    a = observer.simulate(trial, 11)
    check_timeline(a)
    assert a == observer.simulate(trial, np.random.default_rng(11))
    assert a != observer.simulate(trial, 12)
    with pytest.raises(ConfigError, match="visual coherence only"):
        observer.simulate(ObserverTrial(report="audio_direction"), 1)


def test_bistable_coherent_share_and_dwells_match_the_parameters():
    """Share of coherent among answered time -> the chain's stationary share (sigmoid(eta)
    without pauses); dwell means and gamma shape; the pause probability after a percept.

    Every bound is in standard errors computed from the simulated runs, not a fixed margin on
    one seed's draw."""
    params = BistableCoherenceParams(mean_dwell_s=2.0)
    rng = np.random.default_rng(2)
    observer = BistableCoherenceObserver(params)
    trial = ObserverTrial(duration_s=300.0, orientation_deg=(-45, 45), visual_direction="right")
    eta = coherence_log_odds(params, trial)
    runs = [observer.simulate(trial, rng) for _ in range(20)]
    # after a pause the next percept is A with probability p, not the other one, so A percepts
    # are more than half (pi_a of the embedded chain) and the share is above sigmoid(eta):
    # 0.615, not 0.599, here
    p = expit(eta)
    pause = params.uncertain_max * 4 * p * (1 - p)
    pi_a = (1 - pause + pause * p) / (2 - pause)
    share = pi_a * math.exp(eta) / (pi_a * math.exp(eta) + 1 - pi_a)  # mean dwells e^(+-eta/2)
    a = np.array([sum(i.end_s - i.start_s for i in r if i.state == "A") for r in runs])
    b = np.array([sum(i.end_s - i.start_s for i in r if i.state == "B") for r in runs])
    # standard error from the 20 runs' shares; 5 of them since it is estimated from 20 values
    # (t with 19 df: P(|t| > 5) = 8e-5; over 40 seeds the largest |z| was 3.1)
    se = np.std(a / (a + b), ddof=1) / math.sqrt(len(runs))
    measured = a.sum() / (a.sum() + b.sum())
    assert abs(measured - share) < 5 * se, (measured, share, se)
    inner = [i for r in runs for i in r[1:-1]]  # neither the latency nor the censored last
    dwell_a = np.array([i.end_s - i.start_s for i in inner if i.state == "A"])
    se = dwell_a.std(ddof=1) / math.sqrt(dwell_a.size)  # about 1300 dwells: 4 SE is 5 %
    assert abs(dwell_a.mean() - 2.0 * math.exp(eta / 2)) < 4 * se, (dwell_a.mean(), se)
    cv = dwell_a.std() / dwell_a.mean()  # SE of the CV about 0.01 (2 %): 10 % is 5 SE
    assert cv == pytest.approx(1 / math.sqrt(params.dwell_shape), rel=0.1)
    gaps = np.array([i.end_s - i.start_s for i in inner if i.state == "none"])
    se = gaps.std(ddof=1) / math.sqrt(gaps.size)
    assert abs(gaps.mean() - params.none_dwell_s) < 4 * se, (gaps.mean(), se)
    # the gap probability after a percept is uncertain_max * 4 p (1 - p): within 4 binomial
    # standard errors over the percepts (over 40 seeds the largest |z| was 3.3)
    percepts = sum(1 for i in inner if i.state in "AB")
    se = math.sqrt(pause * (1 - pause) / percepts)
    assert abs(len(gaps) / percepts - pause) < 4 * se, (len(gaps) / percepts, pause, se)


def test_bistable_simulated_groups_show_the_thesis_effects():
    rng = np.random.default_rng(5)
    observer = BistableCoherenceObserver()

    def coherent(orientation, direction, n=30):
        trial = ObserverTrial(orientation_deg=orientation, visual_direction=direction)
        return np.mean([percent(observer.simulate(trial, rng), "A") for _ in range(n)])

    by_angle = [coherent(o, "left") for o in [(0, 0), (-23, 23), (-45, 45), (-68, 68)]]
    assert all(a > b + 5 for a, b in zip(by_angle, by_angle[1:], strict=False))  # Fig. 3.1b
    horizontal = (coherent((-45, 45), "left") + coherent((-45, 45), "right")) / 2
    vertical = (coherent((-45, 45), "up") + coherent((-45, 45), "down")) / 2
    assert horizontal > vertical + 5  # Fig. 3.1c
    assert coherent((-45, 45), "right", 60) > coherent((-45, 45), "left", 60)
    # more "no answer" at ambiguity than for the unambiguous single orientation
    none = {o: np.mean([percent(observer.simulate(ObserverTrial(orientation_deg=o,
                                                                visual_direction="left"), rng),
                                "none") for _ in range(30)]) for o in [(0, 0), (-45, 45)]}
    assert none[(-45, 45)] > none[(0, 0)]


def _gamma_terms(dwell, mean, shape, censored=False):
    dist = stats.gamma(shape, scale=mean / shape)
    return dist.logsf(dwell) if censored else dist.logpdf(dwell)


def test_bistable_loglik_equals_the_hand_computed_value():
    p = BistableCoherenceParams(mean_dwell_s=3.0, dwell_shape=3.0, uncertain_max=0.4,
                                none_dwell_s=0.8, none_shape=2.0)
    trial = ObserverTrial(orientation_deg=(-45, 45), visual_direction="up")
    eta = coherence_log_odds(p, trial)
    prob = expit(eta)
    gap = 0.4 * 4 * prob * (1 - prob)
    mean_a, mean_b = 3.0 * math.exp(eta / 2), 3.0 * math.exp(-eta / 2)
    timeline = [(0, 0.7, "none"), (0.7, 5.0, "A"), (5.0, 6.0, "both"), (6.0, 9.0, "B"),
                (9.0, 20.0, "A"), (20.0, 30.0, "B")]
    expected = (math.log(1 - INITIAL_PERCEPT_PROBABILITY) + _gamma_terms(0.7, 0.8, 2.0)
                + math.log(prob) + _gamma_terms(4.3, mean_a, 3.0)
                + math.log(gap) + _gamma_terms(1.0, 0.8, 2.0)  # "both" counts as no answer
                + math.log(1 - prob) + _gamma_terms(3.0, mean_b, 3.0)
                + math.log(1 - gap) + _gamma_terms(11.0, mean_a, 3.0)
                + math.log(1 - gap) + _gamma_terms(10.0, mean_b, 3.0, censored=True))
    assert BistableCoherenceObserver.loglik(p, [trial], [timeline]) == pytest.approx(expected)
    # a timeline already answering at onset uses the initial-percept probability
    early = [(0, 10.0, "B"), (10.0, 30.0, "A")]
    expected_early = (math.log(INITIAL_PERCEPT_PROBABILITY) + math.log(1 - prob)
                      + _gamma_terms(10.0, mean_b, 3.0) + math.log(1 - gap)
                      + _gamma_terms(20.0, mean_a, 3.0, censored=True))
    values = BistableCoherenceObserver.loglik(p, [trial, trial], [timeline, early],
                                              pointwise=True)
    assert values[1] == pytest.approx(expected_early)
    assert values.sum() == pytest.approx(BistableCoherenceObserver.loglik(
        p, [trial, trial], [timeline, early]))


def test_bistable_loglik_recovers_parameters_from_simulated_data():
    truth = BistableCoherenceParams()
    rng = np.random.default_rng(21)
    observer = BistableCoherenceObserver(truth)
    trials = [ObserverTrial(orientation_deg=o, visual_direction=d)
              for o in [(-23, 23), (-45, 45), (-68, 68), (-23, 45), (0, 0), (-90, 90)]
              for d in DIRECTIONS for _ in range(3)]
    data = observer.prepare(trials, [observer.simulate(t, rng) for t in trials])
    for name, low, high in [("coherence_bias", 0.5, 3.5), ("mean_dwell_s", 2.0, 8.0),
                            ("horizontal_bias", -0.5, 1.5), ("separation_slope", 1.0, 4.0)]:
        def nll(x, name=name):
            return -observer.loglik_prepared(truth.replace(**{name: x}), data)

        best = minimize_scalar(nll, bounds=(low, high), method="bounded").x
        # within 4 standard errors from the curvature of the negative log-likelihood at its
        # minimum (0.05, 0.1, 0.07 and 0.05 here). The fixed 15 % / 0.2 margin failed for
        # horizontal_bias on observer seed 11 (0.70 for 0.5); over seeds 1-15 and 21 the
        # largest |z| was 2.8 (z SD 0.9-1.2)
        h = 1e-2 * max(1.0, abs(best))
        curvature = (nll(best + h) - 2 * nll(best) + nll(best - h)) / h**2
        assert curvature > 0 and low + h < best < high - h, (name, best, curvature)
        se = curvature ** -0.5
        assert abs(best - getattr(truth, name)) < 4 * se, (name, best, se)


# ------------------------------------------------------------------------------------------
# audio-visual direction observer


def _av_trials(visual, first, repetitions):
    t, ild = alternating_ild(first)
    return [ObserverTrial(report="audio_direction",
                          orientation_deg=(-45, 45) if visual else None,
                          visual_direction=visual, audio_times_s=t, audio_ild_db=ild)
            for _ in range(repetitions)]


def test_audio_direction_follows_the_sound_without_visual_context():
    rng = np.random.default_rng(4)
    observer = AudioVisualDirectionObserver()
    trial = _av_trials(None, "lr", 1)[0]
    timeline = observer.simulate(trial, rng)
    check_timeline(timeline)
    assert timeline[0] == Interval(0.0, 0.5, "none")  # reaction time
    # over many trials, the report matches the sound's direction (lagged by the reaction time)
    correct = answered = 0.0
    for _ in range(30):
        for start, end, state in observer.simulate(trial, rng):
            if state not in ("A", "B"):
                continue
            mids = np.linspace(start, end, 20, endpoint=False) + (end - start) / 40
            leftward = ild_rate(trial, mids - 0.5) > 0
            correct += np.mean(leftward == (state == "A")) * (end - start)
            answered += end - start
    assert correct / answered > 0.9


def test_visual_context_biases_auditory_direction_and_not_the_reverse():
    """Fig. 3.4: (%L - %R)/(%L + %R) moves toward the visual direction; Fig. 3.6: no auditory
    effect on visual coherence by default."""
    rng = np.random.default_rng(8)
    observer = AudioVisualDirectionObserver()

    def index(visual):
        values = []
        for first in ("lr", "rl"):
            for trial in _av_trials(visual, first, 25):
                r = observer.simulate(trial, rng)
                left, right = percent(r, "A"), percent(r, "B")
                values.append((left - right) / (left + right))
        return np.array(values)

    indices = {v: index(v) for v in ("left", None, "right")}
    left, none, right = (indices[v].mean() for v in ("left", None, "right"))
    # over observer seeds 1-5 and 8 the 12 shifts toward the visual side were 0.165 +- 0.03
    # (least 0.12): 0.05 is 3.8 of their SDs below (a 6e-5 tail each)
    assert left > none + 0.05 and right < none - 0.05, (left, none, right)
    # no context, no bias: within 4 standard errors of the 50 trials' indices (about 0.02;
    # over those seeds the largest |z| was 2.3)
    se = indices[None].std(ddof=1) / math.sqrt(indices[None].size)
    assert abs(none) < 4 * se, (none, se)
    t, ild = one_direction_ild("rl")
    with_sound = ObserverTrial(orientation_deg=(-45, 45), visual_direction="left",
                               audio_times_s=t, audio_ild_db=ild)
    silent = ObserverTrial(orientation_deg=(-45, 45), visual_direction="left")
    p = AudioVisualDirectionParams()
    assert coherence_log_odds(p.visual, with_sound) == coherence_log_odds(p.visual, silent)
    moved = p.visual.replace(audio_weight=1.0)
    assert coherence_log_odds(moved, with_sound) == pytest.approx(
        coherence_log_odds(moved, silent) + 1.0, abs=0.01)
    assert observer.simulate(with_sound, 3) == observer.simulate(silent, 3)


def test_chain_product_equals_the_sequential_forward_recursion():
    rng = np.random.default_rng(0)
    n, length = 3, 37
    m = rng.random((4, n, length))
    initial = rng.random((n, 2))
    got = _chain_loglik(m[0], m[1], m[2], m[3], initial[:, 0], initial[:, 1])
    for k in range(n):
        alpha = initial[k].copy()
        for j in range(length):
            alpha = alpha @ np.array([[m[0, k, j], m[1, k, j]], [m[2, k, j], m[3, k, j]]])
        assert got[k] == pytest.approx(math.log(alpha.sum()))


def test_audio_direction_loglik_recovers_the_visual_weight():
    truth = AudioVisualDirectionParams()
    rng = np.random.default_rng(13)
    observer = AudioVisualDirectionObserver(truth)
    trials = [t for v in ("left", "right", None) for f in ("lr", "rl") for t in _av_trials(v, f, 8)]
    data = observer.prepare(trials, [observer.simulate(t, rng) for t in trials])
    total = observer.loglik_prepared(truth, data)
    assert np.isfinite(total)
    pointwise = observer.loglik_prepared(truth, data, pointwise=True)
    assert pointwise.shape == (len(trials),) and pointwise.sum() == pytest.approx(total)
    for name, low, high in [("visual_weight", 0.0, 4.0),
                            ("ild_rate_sensitivity_s_per_db", 1.5, 8.0),
                            ("leftward_bias", -1.0, 1.0)]:
        def nll(x, name=name):
            return -observer.loglik_prepared(truth.replace(**{name: x}), data)

        best = minimize_scalar(nll, bounds=(low, high), method="bounded").x
        # the standard error from the curvature of the negative log-likelihood at its
        # minimum (0.24, 0.19 and 0.15 here): within 4 of them (over observer seeds 1-7 and
        # 13 the largest |z| was 1.6)
        h = 1e-2 * max(1.0, abs(best))
        curvature = (nll(best + h) - 2 * nll(best) + nll(best - h)) / h**2
        assert curvature > 0 and low + h < best < high - h, (name, best, curvature)
        se = curvature ** -0.5
        assert abs(best - getattr(truth, name)) < 4 * se, (name, best, se)


def test_audio_visual_loglik_mixes_both_reports():
    rng = np.random.default_rng(1)
    observer = AudioVisualDirectionObserver()
    visual = ObserverTrial(orientation_deg=(-45, 45), visual_direction="left")
    audio = _av_trials("left", "lr", 1)[0]
    trials = [visual, audio]
    responses = [observer.simulate(t, rng) for t in trials]
    both = observer.loglik(observer.params, trials, responses, pointwise=True)
    assert both[0] == pytest.approx(BistableCoherenceObserver.loglik(
        observer.params.visual, [visual], [responses[0]]))
    assert both[1] == pytest.approx(observer.loglik(observer.params, [audio], [responses[1]]))


# ------------------------------------------------------------------------------------------
# parameters and populations


@given(st.floats(-3, 3), st.floats(0.2, 10), st.floats(0.05, 0.95), st.floats(0.1, 5))
def test_unconstrained_round_trip(bias, dwell, uncertain, sensitivity):
    p = AudioVisualDirectionParams(
        visual=BistableCoherenceParams(coherence_bias=bias, mean_dwell_s=dwell,
                                       uncertain_max=uncertain),
        ild_rate_sensitivity_s_per_db=sensitivity)
    vector = p.to_unconstrained()
    assert vector.shape == (len(AudioVisualDirectionParams.names()),)
    back = AudioVisualDirectionParams.from_unconstrained(vector)
    for name, value in p.flat().items():
        assert back.flat()[name] == pytest.approx(value, rel=1e-9, abs=1e-12)


def test_parameter_validation_names_the_field():
    with pytest.raises(ConfigError, match="mean_dwell_s"):
        BistableCoherenceParams(mean_dwell_s=0.0)
    with pytest.raises(ConfigError, match="uncertain_max"):
        BistableCoherenceParams(uncertain_max=1.0)
    with pytest.raises(ConfigError, match="unknown"):
        BistableCoherenceParams.from_flat({"mean_dwell": 2.0})
    with pytest.raises(ConfigError, match="entries"):
        BistableCoherenceParams.from_unconstrained(np.zeros(3))
    assert AudioVisualDirectionParams.from_flat({"visual.mean_dwell_s": 2.5}).visual.mean_dwell_s \
        == 2.5


def test_population_draws_are_seeded_and_spread_as_specified():
    population = AudioVisualDirectionObserver.population()
    a, b = population.draw(400, rng=3), population.draw(400, rng=3)
    assert a == b and a != population.draw(400, rng=4)
    x = np.array([p.to_unconstrained() for p in a])
    names = AudioVisualDirectionParams.names()
    centre = population.mean.to_unconstrained()
    np.testing.assert_allclose(x.mean(axis=0), centre, atol=4 * population.sd_vector.max()
                               / math.sqrt(400) + 1e-12)
    np.testing.assert_allclose(x.std(axis=0), population.sd_vector, rtol=0.15, atol=1e-12)
    assert len(names) == x.shape[1]
    fixed = PopulationDistribution(BistableCoherenceParams(), {})
    assert all(p == BistableCoherenceParams() for p in fixed.draw(3, rng=1))
    assert np.isfinite(population.logpdf(a[0]))
    with pytest.raises(ConfigError):
        PopulationDistribution(BistableCoherenceParams(), {"nonsense": 1.0})


# ------------------------------------------------------------------------------------------
# batched likelihoods (many parameter vectors per call, emcee's vectorize=True)


def _mixed_study(seed: int):
    """Trials exercising every branch of the batched likelihoods: visual-coherence trials
    (aperture, plaid, vertical), auditory trials with left/right/vertical/no visual context,
    alternating and one-direction (jumping) sweeps, a shorter trial (padding), a trial without
    sound, and recorded "both" intervals."""
    trials = [ObserverTrial(orientation_deg=o, visual_direction=d, stimulus_kind=k)
              for o, d, k in [((-45, 45), "left", "aperture"), ((-23, 45), "right", "aperture"),
                              ((-68, -45), "up", "plaid")]]
    for visual in ("left", "right", "up", None):
        for sweep in (alternating_ild("lr"), alternating_ild("rl"), one_direction_ild("rl")):
            trials.append(ObserverTrial(report="audio_direction",
                                        orientation_deg=(-45, 45) if visual else None,
                                        visual_direction=visual, audio_times_s=sweep[0],
                                        audio_ild_db=sweep[1]))
    t, ild = alternating_ild("lr", duration=12.0)
    trials.append(ObserverTrial(duration_s=12.0, report="audio_direction",
                                orientation_deg=(-45, 45), visual_direction="left",
                                audio_times_s=t, audio_ild_db=ild))
    trials.append(ObserverTrial(report="audio_direction", orientation_deg=(-45, 45),
                                visual_direction="right"))
    rng = np.random.default_rng(seed)
    observer = AudioVisualDirectionObserver()
    responses = [observer.simulate(trial, rng) for trial in trials]
    start, end, _ = responses[4][1]
    responses[4][1] = Interval(start, end, "both")  # a recorded both-keys interval
    return trials, responses


def test_audio_visual_batch_equals_the_scalar_loglik_to_1e9():
    trials, responses = _mixed_study(3)
    data = AudioVisualDirectionObserver.prepare(trials, responses)
    # every parameter varies between rows, reaction_s included
    rows = AudioVisualDirectionObserver.population().draw(9, rng=11)
    batch = AudioVisualDirectionObserver.loglik_batch(rows, data)
    pointwise = AudioVisualDirectionObserver.loglik_batch(rows, data, pointwise=True)
    assert batch.shape == (9,) and pointwise.shape == (9, len(trials))
    for n, params in enumerate(rows):
        scalar = AudioVisualDirectionObserver.loglik_prepared(params, data)
        assert np.isfinite(scalar)
        assert abs(batch[n] - scalar) <= 1e-9 * abs(scalar)
        np.testing.assert_allclose(pointwise[n], AudioVisualDirectionObserver.loglik_prepared(
            params, data, pointwise=True), rtol=1e-9, atol=0)
    # the same rows as an array in names() order, and a batch of one
    array = np.array([list(p.flat().values()) for p in rows])
    np.testing.assert_array_equal(AudioVisualDirectionObserver.loglik_batch(array, data), batch)
    assert AudioVisualDirectionObserver.loglik_batch(array[4:5], data)[0] == batch[4]


@given(st.floats(0.0, 4.0), st.floats(0.3, 8.0), st.floats(-1.5, 1.5), st.floats(0.02, 0.9),
       st.floats(0.01, 1.0), st.floats(0.12, 1.4), st.floats(0.5, 12.0))
def test_audio_visual_batch_matches_the_scalar_loglik_everywhere(weight, sensitivity, bias,
                                                                 uncertain, rate, reaction,
                                                                 dwell):
    data = _MIXED_DATA
    params = AudioVisualDirectionParams(
        visual=BistableCoherenceParams(mean_dwell_s=dwell), visual_weight=weight,
        ild_rate_sensitivity_s_per_db=sensitivity, leftward_bias=bias,
        uncertain_max=uncertain, redecision_rate_hz=rate, reaction_s=reaction)
    scalar = AudioVisualDirectionObserver.loglik_prepared(params, data)
    batch = AudioVisualDirectionObserver.loglik_batch([params, params.replace(
        leftward_bias=-bias)], data)
    assert abs(batch[0] - scalar) <= 1e-9 * abs(scalar)
    assert batch[1] == pytest.approx(AudioVisualDirectionObserver.loglik_prepared(
        params.replace(leftward_bias=-bias), data), rel=1e-9)


_MIXED_DATA = AudioVisualDirectionObserver.prepare(*_mixed_study(5))


def test_batch_survives_underflow_of_long_improbable_time_lines():
    # a 600 s trial whose report flips every 0.1 s bin: several nats per bin, so the forward
    # probabilities underflow float64 after a few hundred bins and must be rescaled
    t = np.arange(0.0, 600.05, 0.05)
    ild = np.sin(2 * np.pi * t / 10.0)
    trial = ObserverTrial(duration_s=600.0, report="audio_direction", orientation_deg=(0, 0),
                          visual_direction="left", audio_times_s=t, audio_ild_db=ild)
    flips = [Interval(k * 0.1, (k + 1) * 0.1, "AB"[k % 2]) for k in range(6000)]
    data = AudioVisualDirectionObserver.prepare([trial], [flips])
    params = AudioVisualDirectionParams()
    scalar = AudioVisualDirectionObserver.loglik_prepared(params, data)
    assert scalar < -10000 and np.isfinite(scalar)  # far below log(2.2e-308) = -708
    batch = AudioVisualDirectionObserver.loglik_batch([params], data)[0]
    assert abs(batch - scalar) <= 1e-9 * abs(scalar)


def test_batch_gives_minus_infinity_outside_the_parameter_ranges():
    trials, responses = _mixed_study(2)
    data = AudioVisualDirectionObserver.prepare(trials, responses)
    names = AudioVisualDirectionParams.names()
    good = np.array(list(AudioVisualDirectionParams().flat().values()))
    rows = np.tile(good, (4, 1))
    rows[1, names.index("uncertain_max")] = 1.0       # a probability must be in (0, 1)
    rows[2, names.index("visual.mean_dwell_s")] = -2.0  # a duration must be > 0
    rows[3, names.index("leftward_bias")] = np.nan
    values = AudioVisualDirectionObserver.loglik_batch(rows, data)
    assert np.isfinite(values[0]) and np.all(values[1:] == -np.inf)
    assert values[0] == pytest.approx(AudioVisualDirectionObserver.loglik_prepared(
        AudioVisualDirectionParams(), data), rel=1e-9)
    assert np.all(AudioVisualDirectionObserver.loglik_batch(rows, data, pointwise=True)[1:]
                  == -np.inf)
    with pytest.raises(ConfigError, match="rows must be an array"):
        AudioVisualDirectionObserver.loglik_batch(rows[:, :5], data)
    with pytest.raises(ConfigError, match="AudioVisualDirectionParams instances"):
        AudioVisualDirectionObserver.loglik_batch([AudioVisualDirectionParams(),
                                                   BistableCoherenceParams()], data)


def test_bistable_batch_equals_the_scalar_loglik():
    trials = [ObserverTrial(orientation_deg=o, visual_direction=d)
              for o in [(-23, 45), (-45, 45), (-90, 90)] for d in ("left", "right", "up")]
    rng = np.random.default_rng(8)
    observer = BistableCoherenceObserver()
    data = BistableCoherenceObserver.prepare(trials, [observer.simulate(t, rng) for t in trials])
    rows = BistableCoherenceObserver.population().draw(7, rng=2)
    batch = BistableCoherenceObserver.loglik_batch(rows, data)
    for n, params in enumerate(rows):
        scalar = BistableCoherenceObserver.loglik_prepared(params, data)
        assert abs(batch[n] - scalar) <= 1e-12 * abs(scalar)
    np.testing.assert_allclose(BistableCoherenceObserver.loglik_batch(rows, data,
                                                                      pointwise=True)[3],
                               BistableCoherenceObserver.loglik_prepared(rows[3], data,
                                                                         pointwise=True),
                               rtol=1e-12)


# ------------------------------------------------- which parameters a design informs
def _lines(observer, trials, seed=0):
    rng = np.random.default_rng(seed)
    return [observer.simulate(t, rng) for t in trials]


def test_one_orientation_cannot_separate_the_slopes_from_the_bias():
    """In a context experiment each subject sees one orientation, so
    separation_slope, asymmetry_slope and coherence_bias cannot be told apart; only
    horizontal trials cannot inform horizontal_bias."""
    trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
              for d in ("left", "right")] * 3
    responses = _lines(BistableCoherenceObserver(), trials)
    free = ["rightward_bias", "separation_slope", "coherence_bias", "asymmetry_slope",
            "horizontal_bias", "mean_dwell_s"]
    gaps = BistableCoherenceObserver.uninformed_parameters(trials, responses, free)
    assert set(gaps) == {"separation_slope", "asymmetry_slope", "horizontal_bias"}
    assert "(these have 90 deg)" in gaps["separation_slope"]
    assert gaps["separation_slope"].endswith("moves with that of coherence_bias")
    assert gaps["asymmetry_slope"].endswith("its term is 0 in every trial")
    assert "(these have left, right)" in gaps["horizontal_bias"]
    # with the bias held, one separation does inform the slope; more orientations and
    # vertical motion inform everything
    assert BistableCoherenceObserver.uninformed_parameters(
        trials, responses, ["separation_slope", "rightward_bias"]) == {}
    full = [ObserverTrial(orientation_deg=o, visual_direction=d)
            for o in [(-23, 45), (-45, 45), (-68, -45)] for d in ("left", "right", "up")]
    assert BistableCoherenceObserver.uninformed_parameters(
        full, _lines(BistableCoherenceObserver(), full), free) == {}


def test_auditory_parameters_need_audio_direction_trials():
    """A pre-run (visual-coherence trials only) fitted with
    the audio-visual observer gave prior draws as estimates of the auditory parameters."""
    observer = AudioVisualDirectionObserver()
    prerun = [ObserverTrial(orientation_deg=o, visual_direction=d)
              for o in [(-23, 23), (-45, 45), (-68, 68)] for d in ("left", "right")]
    free = ["visual_weight", "ild_rate_sensitivity_s_per_db", "leftward_bias", "uncertain_max",
            "redecision_rate_hz", "visual.coherence_bias", "visual.separation_slope"]
    gaps = AudioVisualDirectionObserver.uninformed_parameters(prerun, _lines(observer, prerun),
                                                              free)
    assert set(gaps) == set(free[:5])
    assert all("audio_direction trials" in reason for reason in gaps.values())
    # the likelihood is indeed flat in them (the reviewer's three points)
    data = AudioVisualDirectionObserver.prepare(prerun, _lines(observer, prerun))
    values = {AudioVisualDirectionObserver.loglik_prepared(
        AudioVisualDirectionParams(visual_weight=w, ild_rate_sensitivity_s_per_db=k,
                                   leftward_bias=b), data)
        for w, k, b in [(2, 4, 0), (-5, 0.1, 3), (9, 30, -2)]}
    assert len(values) == 1
    # sound moving one way only: the bias moves with the sensitivity; a still visual context
    # (vertical motion) informs no visual weight
    t = np.arange(0.0, 10.05, 0.05)
    one_way = ObserverTrial(report="audio_direction", duration_s=10, audio_times_s=t,
                            audio_ild_db=0.8 * t, orientation_deg=(-45, 45),
                            visual_direction="up")
    trials = [one_way] * 4
    gaps = AudioVisualDirectionObserver.uninformed_parameters(trials, _lines(observer, trials),
                                                              free[:3])
    assert set(gaps) == {"visual_weight", "leftward_bias"}
    assert "(0.8 dB/s)" in gaps["leftward_bias"]
    assert AudioVisualDirectionObserver.uninformed_parameters(
        trials, _lines(observer, trials), ["leftward_bias", "uncertain_max"]) == {}


def test_one_registry_names_every_observer_once_with_its_cli_aliases():
    """Protocols, participants.tsv, the simulated backend and `impep fit observer` share it."""
    from impep.analysis.fit import OBSERVERS as FIT_OBSERVERS
    from impep.experiments.backends import OBSERVERS as SIMULATED
    from impep.models.errors import ConfigError
    from impep.models.observers import (
        OBSERVER_KINDS,
        AudioVisualDirectionObserver,
        BistableCoherenceObserver,
        observer_kind,
    )

    assert set(OBSERVER_KINDS) == {"bistable-coherence", "audio-visual-direction"}
    assert SIMULATED == {name: (k.observer, k.params) for name, k in OBSERVER_KINDS.items()}
    assert FIT_OBSERVERS == {"bistable-coherence": BistableCoherenceObserver,
                             "bistable": BistableCoherenceObserver,
                             "audio-visual-direction": AudioVisualDirectionObserver,
                             "audiovisual": AudioVisualDirectionObserver}
    assert observer_kind(AudioVisualDirectionObserver()).name == "audio-visual-direction"
    with pytest.raises(ConfigError, match="unknown observer 'ideal'.*bistable-coherence"):
        observer_kind("ideal")


@pytest.mark.parametrize("cls", [BistableCoherenceObserver, AudioVisualDirectionObserver])
def test_observers_hold_no_random_state(cls):
    """Randomness is an argument (STYLE.md): an observer is its parameters and nothing else,
    so the same generator state gives the same time line whichever observer object draws it."""
    trial = ObserverTrial(orientation_deg=(-45, 45), visual_direction="left")
    observer = cls()
    assert set(vars(observer)) == {"params"}
    with pytest.raises(TypeError):
        observer.simulate(trial)  # no hidden default generator
    one, other = np.random.default_rng(4), np.random.default_rng(4)
    assert observer.simulate(trial, one) == cls().simulate(trial, other)
    assert observer.simulate(trial, one) != observer.simulate(trial, np.random.default_rng(4))
