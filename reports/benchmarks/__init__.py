"""Benchmark cases for ``impep bench``, one module per subsystem.

Each module defines ``cases(quick: bool) -> list[reports.bench.BenchCase]``; the harness in
:mod:`impep.reports.bench` discovers them by name (``impep bench bvm`` runs ``bvm.py``'s cases).
"""
