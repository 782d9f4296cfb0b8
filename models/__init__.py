"""The one Bayesian model library of impep (Ferreira 2010, chs 2, 4 and 5).

Everything that is a model lives here as pure functions of explicit state: the log-spherical
Bayesian Volumetric Map filter (:mod:`impep.models.bvm`), entropy-based active exploration
(:mod:`impep.models.exploration`), the vision, audition and vestibular sensor models
(:mod:`impep.models.sensors`), the stereo, binaural and saliency front-ends
(:mod:`impep.models.frontends`),
camera-IMU calibration (:mod:`impep.models.calibration`), the gaze hierarchy
(:mod:`impep.models.hierarchy`),
the pure perception pipeline (:mod:`impep.models.perception`) and the simulated observers of the
psychophysics experiments (:mod:`impep.models.observers`). This package imports nothing else of
impep; every other package builds on it.
"""
