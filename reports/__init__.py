"""What people look at: figures, HTML/Markdown reports, rerun recordings and benchmarks.

Session, study and simulation reports, the thesis-reproduction report (Figs 2.14-2.18, 4.12,
5.7), rerun recordings of BVM time series, and the ``impep bench`` harness that times every
kernel beside a naive or peer implementation. Imports :mod:`analysis`, :mod:`hardware`,
:mod:`stimuli` and :mod:`models`.
"""
