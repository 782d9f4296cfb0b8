"""Stimulus generators of impep, as pure functions of their parameters (thesis ch. 3 and 6).

Display geometry (:mod:`impep.stimuli.display`), the Alais et al. aperture-grating arrays and plaids
(:mod:`impep.stimuli.gratings`), broadband noise and amplitude-panned audio
(:mod:`impep.stimuli.audio`)
and the virtual rooms shared by human free-viewing trials and simulated IMPEP runs
(:mod:`impep.stimuli.vr`). Arrays out, no windows and no devices; imports only :mod:`models`.
"""
