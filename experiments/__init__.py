"""The top floor: protocols, trial runner, presentation, session data and the ``impep`` CLI.

Protocol files (``protocols/*.toml``, shipped as :mod:`impep.experiments.protocols`) become trial
lists; each trial's stimulus is presented through a backend (simulated observer, replay,
native window, browser) and its response time line is written crash-safely as BIDS data. The
active-perception loop runs the perception pipeline on a real or simulated IMPEP head. May
import every other impep package.
"""
