"""Analysis of session data: BIDS loading, metrics, repeated-measures GLMs and model fits.

Reads the BIDS datasets that :mod:`impep.experiments.data` writes (the column schema lives here,
beside the reader), computes the thesis's per-trial metrics, runs repeated-measures ANOVAs,
fits observer and hierarchy parameters with emcee, detects fixations in eye-tracking logs and
compares models. Imports only :mod:`models` and :mod:`stimuli`.
"""
