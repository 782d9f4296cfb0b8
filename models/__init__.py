"""The one Bayesian model library of impep (Ferreira 2010, chs 2, 4 and 5).

Everything that is a model lives here as pure functions of explicit state: the log-spherical
Bayesian Volumetric Map filter (:mod:`models.bvm`), entropy-based active exploration
(:mod:`models.exploration`), the vision, audition and vestibular sensor models
(:mod:`models.sensors`), the stereo, binaural and saliency front-ends (:mod:`models.frontends`),
camera-IMU calibration (:mod:`models.calibration`), the gaze hierarchy (:mod:`models.hierarchy`),
the pure perception pipeline (:mod:`models.perception`) and the simulated observers of the
psychophysics experiments (:mod:`models.observers`). This package imports nothing else of
impep; every other package builds on it.
"""
