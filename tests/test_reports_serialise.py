"""Recorded test properties reach the xdist controller whatever their type.

``make test`` runs on several workers (pytest-xdist). A worker sends each report to the
controller through execnet, which serialises plain Python values only: a property recorded as
a NumPy scalar crashed the worker and ended the whole run. ``tests/conftest.py`` turns recorded
properties into plain values; under ``make test`` this test would crash its worker without it.
"""

from __future__ import annotations

import numpy as np


def test_a_numpy_property_is_recorded_as_a_plain_value(record_property, request):
    record_property("latency_ms", np.float64(21.44))
    record_property("gains", [np.float32(0.5), (np.int64(2), {"x": np.float64(0.25)})])
    record_property("shape", np.arange(3))
    assert request.node.user_properties[-3][1] == np.float64(21.44)  # converted at report time
