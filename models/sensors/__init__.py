"""Bayesian sensor models: measurements to BVM evidence (thesis sec. 2.3.3, sec. 4.2.2).

Each model turns one modality's measurement into the two arrays the BVM filter consumes,
``loglik_occupied`` and ``loglik_empty`` of ``cfg.shape`` (``log P(Z | [O_C = 1] C)`` and
``log P(Z | [O_C = 0] C)``; equal values, e.g. both zero, carry no evidence):

* :mod:`impep.models.sensors.vision` -- the occlusion-aware direct model of a line of sight
  (eqs 2.17-2.23, Figs 2.11, 2.14, 2.15) and the scatter of a depth map onto the grid (Fig. 4.7);
* :mod:`impep.models.sensors.audition` -- the binaural Bayesian program of Fig. 2.12 with its
  calibration (eqs 4.9a-d), ``P(Z | O_C C)`` and the sound-source map ``P(S_C = 1 | Z C)``;
* :mod:`impep.models.sensors.vestibular` -- the particle filter of Fig. 2.13 over rotation, angular
  velocity and linear acceleration (eqs 2.7-2.8), and the egomotion index shift of the BVM.

The submodules are imported on demand (``from models.sensors import vision``), so importing
this package costs nothing.
"""

from __future__ import annotations

__all__ = ["audition", "vestibular", "vision"]
