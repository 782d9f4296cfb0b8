"""The audio-visual direction observer of sec. 3.2.2 (eq. 3.1, Figs 3.3-3.6)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from impep.models.errors import ConfigError
from impep.models.observers._batch import (
    _Batch,
    _batch_rows,
    _direction_loglik_batch,
    _visual_trials_batch,
)
from impep.models.observers._bistable import (
    _bistable_gaps,
    _bistable_loglik,
    _eta_gaps,
    _prepare_bistable,
    _simulate_bistable,
    _values,
)
from impep.models.observers._direction import (
    _direction_loglik,
    _prepare_direction,
    _simulate_direction,
)
from impep.models.observers.features import _direction_sign, _segment_rates, coherence_log_odds
from impep.models.observers.parameters import AudioVisualDirectionParams
from impep.models.observers.population import (
    _BISTABLE_POPULATION_SD,
    _DIRECTION_POPULATION_SD,
    PopulationDistribution,
)
from impep.models.observers.trials import Interval, ObserverTrial, _rng


class AudioVisualDirectionObserver:
    """Auditory motion direction from panned sound with a visual-context prior (sec. 3.2.2).

    Auditory-direction trials: the observer derives the motion direction from the rate of
    change of the ILD implied by the amplitude panning (:func:`ild_rate`); a hidden bistable
    visual percept (the :class:`BistableCoherenceObserver` process of ``params.visual``, gamma
    dwells) adds ``visual_weight`` toward the global visual direction while it is coherent --
    the asymmetric visual dominance of Fig. 3.4. Decisions and their probabilities are given in
    :class:`AudioVisualDirectionParams`; between decisions the report is held.

    Visual-coherence trials (the second context experiment): the bistable process of
    ``params.visual``, whose ``audio_weight`` (0 by default: Fig. 3.6) adds the audio-visual
    congruence to the coherence log-odds.

    :meth:`loglik` for auditory-direction trials is the forward-algorithm likelihood of the
    report sampled every ``bin_s`` (0.1 s) under the discrete-time version of the process: the
    hidden visual percept is a two-state Markov chain with the same mean dwells (an
    exponential approximation of the gamma dwells, which only shifts the timing of the
    visually triggered decisions), a report is redrawn at auditory direction changes, at visual
    switches and spontaneously, and held otherwise (with a lapse floor of
    :data:`LAPSE_PROBABILITY`). It is smooth in every parameter except ``reaction_s``, on which
    it is piecewise constant at the bin resolution -- hold that one fixed when sampling. The
    2x2 products run as vectorised tree reductions (a few ms for a 12-subject study).
    Visual-coherence trials use the exact likelihood of :class:`BistableCoherenceObserver`.

    Parameters
    ----------
    params : AudioVisualDirectionParams, optional
        This observer's parameters (default: the typical subject).
    """

    params_type: ClassVar[type] = AudioVisualDirectionParams
    reports: ClassVar[tuple[str, ...]] = ("visual_coherence", "audio_direction")
    bin_s: ClassVar[float] = 0.1

    def __init__(self, params: AudioVisualDirectionParams | None = None):
        self.params = AudioVisualDirectionParams() if params is None else params
        if not isinstance(self.params, AudioVisualDirectionParams):
            raise ConfigError("params must be AudioVisualDirectionParams, got "
                              f"{type(self.params).__name__}")

    def simulate(self, trial: ObserverTrial, rng: int | np.random.Generator) -> list[Interval]:
        """One trial's response time line (covers ``[0, trial.duration_s]``, states A/B/none).

        Parameters
        ----------
        trial : ObserverTrial
            An auditory-direction or a visual-coherence trial.
        rng : int or numpy.random.Generator
            The randomness of this trial, passed in (numpy's way: a Generator is advanced in
            place, so passing the same one to successive trials draws fresh responses, and a
            seed or a new Generator of the same seed repeats them). The observer holds no
            random state of its own.
        """
        generator = _rng(rng)
        if trial.report == "visual_coherence":
            return _simulate_bistable(self.params.visual,
                                      coherence_log_odds(self.params.visual, trial),
                                      trial.duration_s, generator)
        return _simulate_direction(self.params, trial, generator)

    @classmethod
    def prepare(cls, trials: Sequence[ObserverTrial], responses: Sequence[Any]) -> dict:
        """Pre-process trials and time lines once for repeated :meth:`loglik_prepared` calls."""
        trials, responses = list(trials), list(responses)
        if len(trials) != len(responses):
            raise ConfigError(f"got {len(trials)} trials but {len(responses)} responses")
        visual = [n for n, t in enumerate(trials) if t.report == "visual_coherence"]
        audio = [n for n, t in enumerate(trials) if t.report == "audio_direction"]
        return {
            "n_trials": len(trials),
            "visual_index": np.array(visual, dtype=int),
            "audio_index": np.array(audio, dtype=int),
            "visual": _prepare_bistable([trials[n] for n in visual],
                                        [responses[n] for n in visual]),
            "audio": _prepare_direction([trials[n] for n in audio],
                                        [responses[n] for n in audio], cls.bin_s),
        }

    @staticmethod
    def loglik_prepared(params: AudioVisualDirectionParams, data: dict, *,
                        pointwise: bool = False) -> float | np.ndarray:
        """:meth:`loglik` on data from :meth:`prepare` (the fast path for samplers)."""
        values = np.zeros(data["n_trials"])
        values[data["visual_index"]] = _bistable_loglik(params.visual, data["visual"])
        values[data["audio_index"]] = _direction_loglik(params, data["audio"])
        return values if pointwise else float(values.sum())

    @staticmethod
    def loglik_batch(params: Sequence[AudioVisualDirectionParams] | np.ndarray, data: dict, *,
                     pointwise: bool = False) -> np.ndarray:
        """:meth:`loglik_prepared` for many parameter vectors in one call.

        The batched form emcee calls with ``vectorize=True`` (a whole half-ensemble of walkers
        per call). Visual-coherence trials use the batched exact likelihood of
        :class:`BistableCoherenceObserver`; auditory-direction trials the same discrete-time
        model as :meth:`loglik_prepared`, with everything that depends on the data only (report
        codes, hold probabilities, the ILD-rate rows of each distinct sound per
        ``reaction_s``) computed once, the decision probabilities on the few distinct
        (sound, visual direction) rows, and the 2 x 2 products as a compiled forward recursion
        over the bins (numba; :func:`_direction_loglik_batch`). About 20 times faster per
        parameter vector than the scalar path on a 60-trial subject, and equal to it to
        rounding (1e-12 relative; tested to 1e-9).

        Parameters
        ----------
        params : sequence of AudioVisualDirectionParams, or array ``(W, P)``
            Parameter vectors; an array holds natural-scale values in the order of
            ``AudioVisualDirectionParams.names()`` (``visual.*`` first). A row outside the
            parameters' ranges gets ``-inf``. Rows may differ in every parameter, including
            ``reaction_s``.
        data : dict
            From :meth:`prepare`.
        pointwise : bool
            Return ``(W, n_trials)`` per-trial values instead of ``(W,)`` totals.

        Returns
        -------
        numpy.ndarray
        """
        rows, valid = _batch_rows(AudioVisualDirectionParams, params)
        batch = _Batch(AudioVisualDirectionParams, rows)
        values = np.zeros((valid.size, data["n_trials"]))
        values[:, data["visual_index"]] = _visual_trials_batch(batch.visual, data)
        values[:, data["audio_index"]] = _direction_loglik_batch(batch, data["audio"])
        values[~valid] = -np.inf
        return values if pointwise else values.sum(axis=1)

    @classmethod
    def loglik(cls, params: AudioVisualDirectionParams, trials: Sequence[ObserverTrial],
               responses: Sequence[Any], *, pointwise: bool = False) -> float | np.ndarray:
        """Log-likelihood of recorded time lines given parameters (see the class docstring).

        Parameters and returns as :meth:`BistableCoherenceObserver.loglik`.
        """
        return cls.loglik_prepared(params, cls.prepare(trials, responses), pointwise=pointwise)

    @staticmethod
    def population() -> PopulationDistribution:
        """The default population of subjects (means: the typical subject)."""
        sd = {f"visual.{k}": v for k, v in _BISTABLE_POPULATION_SD.items()}
        sd.update(_DIRECTION_POPULATION_SD)
        return PopulationDistribution(AudioVisualDirectionParams(), sd)

    @classmethod
    def uninformed_parameters(cls, trials: Sequence[ObserverTrial], responses: Sequence[Any],
                              free: Sequence[str]) -> dict[str, str]:
        """Parameters among ``free`` that these trials cannot inform, with what is lacking.

        The auditory parameters enter the likelihood of audio_direction trials only:
        ``visual_weight`` needs some with leftward or rightward visual motion,
        ``ild_rate_sensitivity_s_per_db`` and ``reaction_s`` some with moving sound,
        ``leftward_bias``, ``uncertain_max`` and ``redecision_rate_hz`` any, and
        ``leftward_bias`` with a free sensitivity sound moving both ways (with one ILD rate
        ``r`` only ``sensitivity * r + bias`` is learnt). The ``visual.*`` parameters follow
        :meth:`BistableCoherenceObserver.uninformed_parameters` on the visual-coherence trials,
        where the coherence log-odds terms and ``visual.mean_dwell_s`` are also informed by
        audio_direction trials with leftward or rightward visual motion (the hidden percept).

        Parameters and returns as :meth:`BistableCoherenceObserver.uninformed_parameters`.

        Examples
        --------
        A pre-run alone (visual-coherence trials) informs none of the auditory parameters:

        >>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction="left")]
        >>> rng = np.random.default_rng(1)
        >>> observer = AudioVisualDirectionObserver()
        >>> gaps = AudioVisualDirectionObserver.uninformed_parameters(
        ...     trials, [observer.simulate(t, rng) for t in trials],
        ...     ["visual_weight", "leftward_bias", "visual.coherence_bias"])
        >>> sorted(gaps)
        ['leftward_bias', 'visual_weight']
        """
        trials, responses = list(trials), list(responses)
        cls.prepare(trials, responses)  # checks the time lines
        free = list(free)
        visual = [n for n, t in enumerate(trials) if t.report == "visual_coherence"]
        audio = [trials[n] for n, t in enumerate(trials) if t.report == "audio_direction"]
        contextual = [t for t in audio if t.has_visual and _direction_sign(t.visual_direction)]
        moving = [t for t in audio if t.has_audio and np.any(_segment_rates(t) != 0)]
        rates = set()
        for trial in audio:
            rates |= ({round(float(r), 6) for r in _segment_rates(trial)} if trial.has_audio
                      else {0.0})
        count = f"(these data have {len(audio)} audio_direction trials"
        rules = {
            "visual_weight": (bool(contextual), "needs audio_direction trials with leftward or "
                                                f"rightward visual motion {count}, "
                                                f"{len(contextual)} of them with such motion)"),
            "ild_rate_sensitivity_s_per_db": (bool(moving), "needs audio_direction trials with "
                                                            f"moving sound {count})"),
            "reaction_s": (bool(moving), "needs audio_direction trials with moving sound "
                                         f"{count})"),
            "leftward_bias": (bool(audio), f"needs audio_direction trials {count})"),
            "uncertain_max": (bool(audio), f"needs audio_direction trials {count})"),
            "redecision_rate_hz": (bool(audio), f"needs audio_direction trials {count})"),
        }
        out = {name: text for name, (ok, text) in rules.items() if name in free and not ok}
        if ("leftward_bias" in free and "leftward_bias" not in out and len(rates) < 2
                and "ild_rate_sensitivity_s_per_db" in free
                and "ild_rate_sensitivity_s_per_db" not in out):
            out["leftward_bias"] = (
                "needs sound moving both leftward and rightward (or still) while "
                "ild_rate_sensitivity_s_per_db is free: with one ILD rate "
                f"({_values(rates, ' dB/s')}) the bias moves with the sensitivity")
        visual_data = _prepare_bistable([trials[n] for n in visual],
                                        [responses[n] for n in visual])
        out.update(_eta_gaps([trials[n] for n in visual] + contextual, free, "visual."))
        out.update(_bistable_gaps(visual_data, free, "visual.",
                                  dwell_elsewhere=bool(contextual)))
        return out
