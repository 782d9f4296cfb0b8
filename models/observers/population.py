"""Between-subject populations of observer parameters (simulated studies, hierarchical
fits)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from impep.models.errors import ConfigError, check_range
from impep.models.observers.trials import _rng

# --------------------------------------------------------------------------------------------
# Populations

#: Between-subject SD of each parameter on its unconstrained scale (log for positive
#: parameters, logit for probabilities). Chosen so that simulated groups spread like the
#: thesis's 11-15 subjects: individual most-ambiguous conditions differ (sec. 3.2.2), and the
#: group effects of Figs 3.1c and 3.4 stay visible.
_BISTABLE_POPULATION_SD = {
    "coherence_bias": 0.5, "separation_slope": 0.2, "asymmetry_slope": 0.2,
    "horizontal_bias": 0.3, "rightward_bias": 0.3, "mean_dwell_s": 0.3, "dwell_shape": 0.2,
    "uncertain_max": 0.5, "none_dwell_s": 0.3, "none_shape": 0.2, "audio_weight": 0.1,
}
_DIRECTION_POPULATION_SD = {
    "ild_rate_sensitivity_s_per_db": 0.3, "visual_weight": 0.5, "leftward_bias": 0.3,
    "reaction_s": 0.2, "uncertain_max": 0.5, "redecision_rate_hz": 0.3,
}


@dataclass(frozen=True)
class PopulationDistribution:
    """Independent normal distribution of subjects' parameters on the unconstrained scale.

    Parameters
    ----------
    mean : BistableCoherenceParams or AudioVisualDirectionParams
        The population-mean subject (its unconstrained vector is the normal's mean).
    sd : mapping of str to float
        Between-subject SD per flat parameter name (on the unconstrained scale, >= 0); names not
        given have SD 0 (fixed in the population).

    Examples
    --------
    >>> from impep.models.observers import BistableCoherenceObserver
    >>> population = BistableCoherenceObserver.population()
    >>> subjects = population.draw(12, rng=7)
    >>> len(subjects), subjects[0] == population.draw(12, rng=7)[0]
    (12, True)
    """

    mean: Any
    sd: Mapping[str, float]

    def __post_init__(self) -> None:
        names = self.mean.names()
        unknown = set(self.sd) - set(names)
        if unknown:
            raise ConfigError(f"population sd names unknown parameters {sorted(unknown)}")
        for name, value in self.sd.items():
            check_range(f"sd[{name}]", value, low=0.0)

    @property
    def sd_vector(self) -> np.ndarray:
        """SDs in the order of ``mean.names()``."""
        return np.array([float(self.sd.get(n, 0.0)) for n in self.mean.names()])

    def draw(self, n: int, rng: int | np.random.Generator | None = None) -> list:
        """``n`` subjects' parameters, independently drawn.

        Parameters
        ----------
        n : int
            Number of subjects, >= 1.
        rng : int or numpy.random.Generator
            Seed or generator.
        """
        check_range("n", n, low=1)
        generator = _rng(rng)
        centre, spread = self.mean.to_unconstrained(), self.sd_vector
        draws = centre + spread * generator.standard_normal((int(n), centre.size))
        names, exact = self.mean.names(), self.mean.flat()
        out = []
        for row in draws:
            values = type(self.mean).from_unconstrained(row).flat()
            # parameters fixed in the population keep their value exactly (no exp(log x))
            values.update({k: exact[k] for k, s in zip(names, spread, strict=True) if s == 0})
            out.append(type(self.mean).from_flat(values))
        return out

    def logpdf(self, params: Any) -> float:
        """Log density of one subject's parameters on the unconstrained scale (fixed ones
        ignored)."""
        x, centre, spread = params.to_unconstrained(), self.mean.to_unconstrained(), self.sd_vector
        free = spread > 0
        z = (x[free] - centre[free]) / spread[free]
        return float(-0.5 * np.sum(z * z) - np.sum(np.log(spread[free]))
                     - 0.5 * free.sum() * math.log(2 * math.pi))
