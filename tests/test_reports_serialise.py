"""Recorded test properties reach the xdist controller whatever their type.

``make test`` runs on several workers (pytest-xdist). A worker sends each report to the
controller through execnet, which serialises plain Python values only: a property recorded as
a NumPy scalar crashed the worker and ended the whole run. ``tests/conftest.py`` turns recorded
properties into plain values when the report is made.
"""

from __future__ import annotations

import execnet
import numpy as np
import pytest


def _conftest(request):
    """The suite's conftest module, as pytest loaded it (test modules cannot import it)."""
    for plugin in request.config.pluginmanager.get_plugins():
        if getattr(plugin, "__file__", "").endswith("tests/conftest.py"):
            return plugin
    raise AssertionError("tests/conftest.py is not loaded")


def test_recorded_numpy_values_become_values_execnet_can_send(request):
    raw = [("latency_ms", np.float64(21.44)),
           ("gains", [np.float32(0.5), (np.int64(2), {"x": np.float64(0.25)})]),
           ("shape", np.arange(3))]
    with pytest.raises(execnet.DataFormatError):  # what crashed a worker
        execnet.dumps(raw)
    plain = [(name, _conftest(request)._plain(value)) for name, value in raw]
    assert execnet.loads(execnet.dumps(plain)) == [
        ("latency_ms", 21.44), ("gains", [0.5, [2, {"x": 0.25}]]), ("shape", [0, 1, 2])]


def test_a_numpy_property_is_recorded_without_crashing_a_worker(record_property):
    """Under ``make test`` (xdist) this test's report crosses to the controller."""
    record_property("latency_ms", np.float64(21.44))
