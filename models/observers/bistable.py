"""The bistable coherence observer of sec. 3.2.1 (Figs 3.1-3.2)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from impep.models.errors import ConfigError
from impep.models.observers._batch import _Batch, _batch_rows, _bistable_loglik_batch
from impep.models.observers._bistable import (
    _bistable_gaps,
    _bistable_loglik,
    _BistableData,
    _eta_gaps,
    _prepare_bistable,
    _simulate_bistable,
)
from impep.models.observers.features import coherence_log_odds
from impep.models.observers.parameters import BistableCoherenceParams
from impep.models.observers.population import _BISTABLE_POPULATION_SD, PopulationDistribution
from impep.models.observers.trials import Interval, ObserverTrial, _rng


class BistableCoherenceObserver:
    """Bistable coherent/incoherent motion percepts with gamma dwell times (sec. 3.2.1, 3.3).

    The response process is a semi-Markov chain over A (coherent), B (incoherent) and no
    answer: a trial opens with no answer for a gamma reaction latency (or, with probability
    :data:`INITIAL_PERCEPT_PROBABILITY`, with a percept already reported); from no answer the
    percept becomes coherent with probability ``p = sigmoid(eta)``; a percept is followed by the
    other one, or by a no-answer pause with probability ``uncertain_max * 4 p (1 - p)``. Dwell
    times are gamma distributed (see :class:`BistableCoherenceParams`); the trial end censors
    the last one.

    :meth:`loglik` is the exact log-likelihood of recorded time lines under this process:
    the sum over intervals of the log transition probability and the log gamma density of the
    dwell (the log survival function for the censored last interval). It is smooth in every
    parameter and vectorised over all intervals of all trials (about a millisecond for a
    12-subject study).

    Parameters
    ----------
    params : BistableCoherenceParams, optional
        This observer's parameters (default: the typical subject).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(3)
    >>> observer = BistableCoherenceObserver()
    >>> easy = ObserverTrial(orientation_deg=(0, 0), visual_direction="right")
    >>> hard = ObserverTrial(orientation_deg=(-90, 90), visual_direction="right")
    >>> def coherent(trial):
    ...     runs = [observer.simulate(trial, rng) for _ in range(20)]
    ...     return np.mean([sum(i.end_s - i.start_s for i in r if i.state == "A") for r in runs])
    >>> bool(coherent(easy) > coherent(hard))
    True
    """

    params_type: ClassVar[type] = BistableCoherenceParams
    reports: ClassVar[tuple[str, ...]] = ("visual_coherence",)

    def __init__(self, params: BistableCoherenceParams | None = None):
        self.params = BistableCoherenceParams() if params is None else params
        if not isinstance(self.params, BistableCoherenceParams):
            raise ConfigError("params must be BistableCoherenceParams, got "
                              f"{type(self.params).__name__}")

    def simulate(self, trial: ObserverTrial, rng: int | np.random.Generator) -> list[Interval]:
        """One trial's response time line (covers ``[0, trial.duration_s]``, states A/B/none).

        Parameters
        ----------
        trial : ObserverTrial
            A visual-coherence trial.
        rng : int or numpy.random.Generator
            The randomness of this trial, passed in (numpy's way: a Generator is advanced in
            place, so passing the same one to successive trials draws fresh responses, and a
            seed or a new Generator of the same seed repeats them). The observer holds no
            random state of its own.

        Raises
        ------
        ConfigError
            When the trial asks for another report.
        """
        if trial.report != "visual_coherence":
            raise ConfigError("BistableCoherenceObserver reports visual coherence only, the trial"
                              f" asks for {trial.report!r}; use AudioVisualDirectionObserver")
        generator = _rng(rng)
        return _simulate_bistable(self.params, coherence_log_odds(self.params, trial),
                                  trial.duration_s, generator)

    @staticmethod
    def prepare(trials: Sequence[ObserverTrial], responses: Sequence[Any]) -> _BistableData:
        """Pre-process trials and time lines once for repeated :meth:`loglik_prepared` calls."""
        for trial in trials:
            if trial.report != "visual_coherence":
                raise ConfigError("BistableCoherenceObserver.loglik takes visual-coherence trials"
                                  f" only, got {trial.report!r}")
        return _prepare_bistable(trials, responses)

    @staticmethod
    def loglik_prepared(params: BistableCoherenceParams, data: _BistableData, *,
                        pointwise: bool = False) -> float | np.ndarray:
        """:meth:`loglik` on data from :meth:`prepare` (the fast path for samplers)."""
        values = _bistable_loglik(params, data)
        return values if pointwise else float(values.sum())

    @staticmethod
    def loglik_batch(params: Sequence[BistableCoherenceParams] | np.ndarray,
                     data: _BistableData, *, pointwise: bool = False) -> np.ndarray:
        """:meth:`loglik_prepared` for many parameter vectors in one call.

        The batched form emcee calls with ``vectorize=True`` (a whole half-ensemble of walkers
        per call): the same expressions evaluated on ``(W, ...)`` arrays.

        Parameters
        ----------
        params : sequence of BistableCoherenceParams, or array ``(W, P)``
            Parameter vectors; an array holds natural-scale values in the order of
            ``BistableCoherenceParams.names()``. A row outside the parameters' ranges gets
            ``-inf`` (it is not an error: samplers propose such rows).
        data
            From :meth:`prepare`.
        pointwise : bool
            Return ``(W, n_trials)`` per-trial values instead of ``(W,)`` totals.

        Returns
        -------
        numpy.ndarray
            Equal to :meth:`loglik_prepared` of each row to rounding (1e-12 relative).
        """
        rows, valid = _batch_rows(BistableCoherenceParams, params)
        values = _bistable_loglik_batch(_Batch(BistableCoherenceParams, rows), data)
        values[~valid] = -np.inf
        return values if pointwise else values.sum(axis=1)

    @classmethod
    def loglik(cls, params: BistableCoherenceParams, trials: Sequence[ObserverTrial],
               responses: Sequence[Any], *, pointwise: bool = False) -> float | np.ndarray:
        """Log-likelihood of recorded time lines given parameters (see the class docstring).

        Parameters
        ----------
        params : BistableCoherenceParams
            Parameters to evaluate.
        trials : sequence of ObserverTrial
            The trials, one per time line.
        responses : sequence
            Per trial, a sequence of ``(start_s, end_s, state)`` (or an object with
            ``.intervals``, such as ``impep.experiments.responses.ResponseTimeline``).
        pointwise : bool
            Return the per-trial values (for LOO/WAIC) instead of their sum.

        Returns
        -------
        float or numpy.ndarray
            The total log-likelihood, or one value per trial.
        """
        return cls.loglik_prepared(params, cls.prepare(trials, responses), pointwise=pointwise)

    @staticmethod
    def population() -> PopulationDistribution:
        """The default population of subjects (means: the typical subject)."""
        return PopulationDistribution(BistableCoherenceParams(), _BISTABLE_POPULATION_SD)

    @classmethod
    def uninformed_parameters(cls, trials: Sequence[ObserverTrial], responses: Sequence[Any],
                              free: Sequence[str]) -> dict[str, str]:
        """Parameters among ``free`` that these trials cannot inform, with what is lacking.

        Fitted anyway, their posteriors would be their priors (or, for terms that move
        together, only their sum would be learnt). The coherence log-odds terms are checked
        by the rank of their feature columns (:func:`_eta_gaps`: the slopes need two or more
        separations / asymmetries when ``coherence_bias`` is free, ``horizontal_bias``
        horizontal and vertical motion, ``rightward_bias`` leftward and rightward aperture
        trials, ``audio_weight`` varying audio-visual congruence); the dwell parameters need
        reported percepts, ``uncertain_max`` a percept followed by another interval, and
        ``none_*`` no-answer intervals.

        Parameters
        ----------
        trials, responses
            As for :meth:`loglik` (visual-coherence trials).
        free : sequence of str
            Parameter names (flat).

        Returns
        -------
        dict of str to str
            ``{name: reason}``; empty when every free parameter is informed.

        Examples
        --------
        >>> trials = [ObserverTrial(orientation_deg=(-45, 45), visual_direction=d)
        ...           for d in ("left", "right")]
        >>> rng = np.random.default_rng(1)
        >>> observer = BistableCoherenceObserver()
        >>> gaps = BistableCoherenceObserver.uninformed_parameters(
        ...     trials, [observer.simulate(t, rng) for t in trials],
        ...     ["coherence_bias", "separation_slope", "rightward_bias"])
        >>> list(gaps)
        ['separation_slope']
        >>> need, why = gaps["separation_slope"].split(": ")
        >>> need
        'needs trials at two or more angular separations of the gratings (these have 90 deg)'
        >>> why
        'here its term moves with that of coherence_bias'
        """
        data = cls.prepare(trials, responses)
        return {**_eta_gaps(list(trials), free), **_bistable_gaps(data, free)}
