"""Sensory front-ends: raw images and ear signals -> the measurements the sensor models take.

The front-ends of the thesis's sensory processing (sec. 2.2.2, sec. 4.2.1, sec. 5.3.1):

- :mod:`impep.models.frontends.stereo` -- a rectified stereo pair -> disparity,
  left-right-consistency
  confidence lambda, depth (eq. 4.4) and cyclopean image (eq. 2.3), with an optional Henkel
  coherence-detection population code (eqs 2.1-2.2);
- :mod:`impep.models.frontends.binaural` -- the binaural processor of Fig. 2.6: gammatone
  filterbank,
  inner-hair-cell neural activity pattern, Faller & Merimaa running cross-correlation cues,
  interaural-coherence cue selection (eq. 2.4), energy noise gate (eq. 2.5), multiple-looks
  histograms and summary cross-correlogram, and the measurement vector Z (eq. 2.6);
- :mod:`impep.models.frontends.saliency` -- visual conspicuity maps (optical flow, faces, Itti-Koch)
  and their projection onto the log-spherical grid (sec. 5.3.1).

Like the rest of :mod:`models`, these modules import nothing of impep outside :mod:`models`.
"""

__all__: list[str] = []
