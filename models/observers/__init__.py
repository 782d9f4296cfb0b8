"""Simulated observers for the psychophysics tasks of thesis ch. 3 (the ideal observer of Fig. 2.2).

An observer stands in for a person inside the same experimental procedure (sec. 2.1, Fig. 2.2):
it receives the parameters of a trial's stimulus and answers with a *response time line*, the
list of "A answered", "B answered" and "no answer" intervals of sec. 3.2.2, exactly like the
key-held Q/P reports of a subject. Two observers cover the six experiments of ch. 3:

:class:`BistableCoherenceObserver`
    Reports the coherence of the Alais et al. (1998) aperture stimulus or of a plaid (sec. 3.2.1,
    Exps 1-3; the pre-run and the second context experiment of sec. 3.2.2). Its percept
    alternates between coherent (A, key Q) and incoherent (B, key P) with gamma-distributed
    dwell times (the standard renewal model of bistable perception); the share of coherent time
    falls with the angular separation of the two gratings (Fig. 3.1b) and with the asymmetry of
    the pair about the global motion axis (the -68/-45 exception of sec. 3.2.1), and rises with a
    direction prior: horizontal > vertical, and right > left for discontinuous (aperture) cues
    only (sec. 3.3). Near perfect ambiguity it more often pauses with no answer.

:class:`AudioVisualDirectionObserver`
    Judges the direction of amplitude-panned auditory motion (first context experiment of sec.
    3.2.2; A = right-to-left, key Q; B = left-to-right, key P) from the rate of change of the
    interaural level difference the panning implies (eq. 3.1, sec. 2.2.2), with a visual-context
    prior of adjustable weight that acts while its (hidden, bistable) visual percept is coherent
    -- visual dominance, Fig. 3.4 -- and reports visual coherence in the second context
    experiment with an auditory influence that is zero by default (Fig. 3.6).

Both take parameters as frozen dataclasses, draw from an explicit ``numpy.random.Generator``,
give a log-likelihood ``loglik(params, trials, responses)`` of recorded time lines for fitting
(emcee in :mod:`analysis`), and define a population distribution from which
``impep run --participants N`` draws each simulated subject's parameters.

Conventions
-----------
* Times are seconds from stimulus onset; a trial's response window is ``[0, duration_s]``.
* Response states are ``"A"``, ``"B"``, ``"both"`` (both keys held) and ``"none"``. The
  observers never answer ``"both"``; their likelihoods treat a recorded ``"both"`` as no answer.
* Directions are the global motion directions of the display: ``"left"``, ``"right"``,
  ``"up"``, ``"down"``. Leftward is positive (the X axis of the egocentric frame points left).
* The interaural level difference is ``ild_db = 20 log10(g_l / g_r)`` (positive: louder on the
  left), sampled at ``audio_times_s``; its rate of change is the motion evidence.

References
----------
Ferreira (2010), sec. 2.1 (Figs 2.1-2.2), sec. 2.2.2, sec. 3.2.1 (Figs 3.1-3.2), sec. 3.2.2
(eq. 3.1, Figs 3.3-3.6), sec. 3.3. Alais, van der Smagt, van den Berg & van de Grind (1998),
Local and global factors affecting the coherent motion of gratings presented in multiple
apertures, Vision Research 38. Levelt (1967) and Brascamp et al. (2005) for gamma-distributed
dominance durations of bistable percepts.

Examples
--------
>>> import numpy as np
>>> from impep.models.observers import BistableCoherenceObserver, ObserverTrial
>>> trial = ObserverTrial(orientation_deg=(-45.0, 45.0), visual_direction="right")
>>> observer = BistableCoherenceObserver()
>>> timeline = observer.simulate(trial, np.random.default_rng(1))
>>> timeline[0].start_s, round(timeline[-1].end_s, 6)
(0.0, 30.0)
>>> {interval.state for interval in timeline} <= {"A", "B", "none"}
True
>>> bool(np.isfinite(observer.loglik(observer.params, [trial], [timeline])))
True
"""

from __future__ import annotations

from impep.models.observers.bistable import BistableCoherenceObserver
from impep.models.observers.direction import AudioVisualDirectionObserver
from impep.models.observers.features import (
    audio_visual_congruence,
    coherence_log_odds,
    ild_rate,
    orientation_features,
)
from impep.models.observers.parameters import AudioVisualDirectionParams, BistableCoherenceParams
from impep.models.observers.population import PopulationDistribution
from impep.models.observers.registry import OBSERVER_KINDS, ObserverKind, observer_kind
from impep.models.observers.trials import (
    DIRECTIONS,
    INITIAL_PERCEPT_PROBABILITY,
    LAPSE_PROBABILITY,
    MAX_MOTION_RATE_DB_S,
    OVERLAP_TOLERANCE_S,
    RESPONSE_STATES,
    Interval,
    ObserverTrial,
    checked_intervals,
)

__all__ = [
    "Interval",
    "ObserverTrial",
    "BistableCoherenceParams",
    "AudioVisualDirectionParams",
    "BistableCoherenceObserver",
    "AudioVisualDirectionObserver",
    "PopulationDistribution",
    "ObserverKind",
    "OBSERVER_KINDS",
    "observer_kind",
    "orientation_features",
    "coherence_log_odds",
    "ild_rate",
    "audio_visual_congruence",
    "checked_intervals",
    "RESPONSE_STATES",
    "OVERLAP_TOLERANCE_S",
    "DIRECTIONS",
    "MAX_MOTION_RATE_DB_S",
    "INITIAL_PERCEPT_PROBABILITY",
    "LAPSE_PROBABILITY",
]
