"""Fixation-prediction metrics of the saliency-benchmark community, on log-spherical maps.

The fitted hierarchy's gaze posterior ``P([G^t = C] | ...)`` (eq. 5.5) is a prediction of where
a person looks next; it is scored against held-out human fixations with the metrics of the
MIT/Tuebingen saliency benchmarks (Bylinskii, Judd, Oliva, Torralba & Durand 2019, "What do
different evaluation metrics tell us about saliency models?", IEEE TPAMI 41):

* :func:`auc_judd` -- area under the ROC curve with the fixated cells as positives and every
  other cell as a negative (ties count half, so a constant map scores 0.5);
* :func:`auc_shuffled` -- the same with negatives drawn from fixations of *other* time steps or
  trials, which discounts a centre bias shared by all fixations;
* :func:`nss` -- normalised scanpath saliency: the mean z-score of the map at the fixations;
* :func:`cc` -- Pearson's linear correlation between the map and a fixation density map
  (fixations blurred with a Gaussian, :func:`fixation_density`).

Maps here live on the BVM grid ``(N, n_theta, n_phi)`` (any shape works); a fixation is a cell.
Baselines: :func:`centre_bias_map` (straight-ahead prior) and a uniform map. A uniform map has
AUC 0.5, NSS 0 and CC 0 (its z-score and correlation are defined as 0: a map that does not vary
predicts nothing).

Examples
--------
>>> import numpy as np
>>> saliency = np.zeros((1, 4, 4)); saliency[0, 1, 2] = 1.0
>>> fixated = np.zeros((1, 4, 4), bool); fixated[0, 1, 2] = True
>>> auc_judd(saliency, fixated), round(nss(saliency, fixated), 3)
(1.0, 3.873)
>>> auc_judd(np.ones((1, 4, 4)), fixated), nss(np.ones((1, 4, 4)), fixated)
(0.5, 0.0)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage, stats

from impep.models.bvm import BVMConfig
from impep.models.errors import ConfigError

__all__ = [
    "auc_judd",
    "auc_shuffled",
    "cc",
    "centre_bias_map",
    "fixation_density",
    "fixation_mask",
    "nss",
    "score_maps",
]


def fixation_mask(shape: Sequence[int], cells) -> np.ndarray:
    """Boolean map with ``True`` at each fixated cell (rows ``(k, i, j)`` or flat indices)."""
    mask = np.zeros(tuple(shape), dtype=bool)
    cells = np.asarray(cells)
    if cells.size:
        flat = cells if cells.ndim == 1 else np.ravel_multi_index(tuple(cells.T), mask.shape)
        mask.ravel()[np.asarray(flat, dtype=int)] = True
    return mask


def _check(saliency, fixations) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(saliency, dtype=float)
    f = np.asarray(fixations, dtype=bool)
    if s.shape != f.shape:
        raise ConfigError(f"saliency map {s.shape} and fixation mask {f.shape} differ in shape")
    if not f.any():
        raise ConfigError("the fixation mask has no fixated cell")
    if not np.all(np.isfinite(s)):
        raise ConfigError("the saliency map must be finite")
    return s.ravel(), f.ravel()


def _auc(positives: np.ndarray, negatives: np.ndarray) -> float:
    """ROC area of positive vs negative scores, ties counted half (Mann-Whitney U / n m)."""
    ranks = stats.rankdata(np.concatenate([positives, negatives]))
    n, m = positives.size, negatives.size
    u = ranks[:n].sum() - n * (n + 1) / 2.0
    return float(u / (n * m))


def auc_judd(saliency, fixations) -> float:
    """AUC with the fixated cells as positives and the other cells as negatives.

    The threshold-free (Mann-Whitney) form of Judd et al.'s AUC (the MIT benchmark's
    ``AUC_Judd`` counts false positives over the non-fixated pixels): the probability that a
    fixated cell scores above a random non-fixated cell, ties counted half.

    Parameters
    ----------
    saliency : array
        Predicted map (any monotone scale: density, log density, probability).
    fixations : bool array, same shape
        Fixated cells.
    """
    s, f = _check(saliency, fixations)
    if f.all():
        raise ConfigError("every cell is fixated: there are no negatives for the AUC")
    return _auc(s[f], s[~f])


def auc_shuffled(saliency, fixations, other_fixations) -> float:
    """Shuffled AUC: negatives are the cells fixated at other times or in other trials.

    Parameters
    ----------
    saliency : array
        Predicted map.
    fixations : bool array
        Fixated cells of this map (positives).
    other_fixations : bool array
        Cells fixated elsewhere (negatives); cells that are also positives are kept, as in
        the benchmark's definition.
    """
    s, f = _check(saliency, fixations)
    other = np.asarray(other_fixations, dtype=bool).ravel()
    if other.shape != f.shape or not other.any():
        raise ConfigError("other_fixations must be a non-empty mask of the map's shape")
    return _auc(s[f], s[other])


def nss(saliency, fixations) -> float:
    """Normalised scanpath saliency: mean of the standardised map at the fixated cells.

    0 for a constant map (which predicts nothing).
    """
    s, f = _check(saliency, fixations)
    sd = s.std()
    if sd == 0.0:
        return 0.0
    return float(((s - s.mean()) / sd)[f].mean())


def cc(saliency, density) -> float:
    """Pearson correlation of a predicted map and a fixation density map (0 if either is
    constant)."""
    a = np.asarray(saliency, dtype=float).ravel()
    b = np.asarray(density, dtype=float).ravel()
    if a.shape != b.shape:
        raise ConfigError(f"maps differ in size: {a.size} vs {b.size}")
    if a.std() == 0.0 or b.std() == 0.0:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def fixation_density(shape: Sequence[int], cells, *, sigma_cells: float = 1.0,
                     wrap_azimuth: bool = True) -> np.ndarray:
    """Fixations blurred by a Gaussian of ``sigma_cells`` cells in azimuth and elevation.

    The blur acts over the angular indices only (a fixation's distance cell is uncertain by
    itself and the metric compares directions); azimuth wraps on a full-circle map. Normalised
    to sum to 1.
    """
    counts = np.zeros(tuple(shape), dtype=float)
    cells = np.asarray(cells)
    flat = cells if cells.ndim == 1 else np.ravel_multi_index(tuple(cells.T), counts.shape)
    np.add.at(counts.ravel(), np.asarray(flat, dtype=int), 1.0)
    angular = counts.sum(axis=0)
    modes = ("wrap" if wrap_azimuth else "nearest", "nearest")
    blurred = ndimage.gaussian_filter(angular, sigma=sigma_cells, mode=modes)
    out = np.broadcast_to(blurred, counts.shape) / counts.shape[0]
    return out / out.sum()


def centre_bias_map(cfg: BVMConfig, *, sigma_deg: float = 20.0) -> np.ndarray:
    """Centre-bias baseline: a Gaussian of ``sigma_deg`` around straight ahead (theta = phi =
    0), the same at every distance -- the strongest generic predictor of where people look
    (Tatler 2007), shared by every fixation.
    """
    _, theta, phi = cfg.cell_centers()
    angle2 = np.degrees(np.asarray(theta)) ** 2 + np.degrees(np.asarray(phi)) ** 2
    density = np.exp(-0.5 * angle2 / sigma_deg ** 2)
    return np.broadcast_to(density, cfg.shape) / np.broadcast_to(density, cfg.shape).sum()


def score_maps(maps, cells, *, sigma_cells: float = 1.0, wrap_azimuth: bool = True,
               groups=None) -> dict[str, float]:
    """AUC, shuffled AUC, NSS and CC of per-fixation predicted maps against fixations.

    Parameters
    ----------
    maps : array, shape ``(T, *grid)``
        The map predicted before fixation ``t`` (e.g. the gaze posterior).
    cells : int array, shape ``(T,)`` (flat) or ``(T, 3)``
        The cell actually fixated at each ``t`` (held-out data).
    sigma_cells : float
        Blur of the fixation density for CC.
    groups : array of shape ``(T,)`` or None
        Trial/subject label per fixation. CC compares the time-averaged prediction with the
        fixation density of each group (averaged over groups); shuffled-AUC negatives of a
        fixation are the fixations of the *other* groups (or of the other time steps when there
        is a single group).

    Returns
    -------
    dict
        ``auc`` (mean over fixations of :func:`auc_judd`), ``sauc``, ``nss`` (means over
        fixations), ``cc`` (mean over groups) and ``n_fixations``.
    """
    maps = np.asarray(maps, dtype=float)
    grid = maps.shape[1:]
    cells = np.asarray(cells)
    flat = cells if cells.ndim == 1 else np.ravel_multi_index(tuple(cells.T), grid)
    if flat.shape[0] != maps.shape[0]:
        raise ConfigError(f"{maps.shape[0]} maps but {flat.shape[0]} fixations")
    groups = np.zeros(flat.shape[0], dtype=int) if groups is None else np.asarray(groups)
    auc, sauc, scores = [], [], []
    labels = np.unique(groups)
    for t in range(flat.shape[0]):
        mask = fixation_mask(grid, flat[t:t + 1])
        auc.append(auc_judd(maps[t], mask))
        scores.append(nss(maps[t], mask))
        others = flat[groups != groups[t]] if labels.size > 1 else np.delete(flat, t)
        if others.size:
            sauc.append(auc_shuffled(maps[t], mask, fixation_mask(grid, others)))
    ccs = [cc(maps[groups == g].mean(axis=0),
              fixation_density(grid, flat[groups == g], sigma_cells=sigma_cells,
                               wrap_azimuth=wrap_azimuth)) for g in labels]
    return {"auc": float(np.mean(auc)), "sauc": float(np.mean(sauc)) if sauc else np.nan,
            "nss": float(np.mean(scores)), "cc": float(np.mean(ccs)),
            "n_fixations": int(flat.shape[0])}
