"""Shared test configuration: the hypothesis profiles.

Two profiles, chosen with the environment variable ``IMPEP_HYPOTHESIS_PROFILE``:

``impep`` (the default, what ``make test`` and CI run, whatever the environment)
    Derandomized: the examples are derived from each test's source, so every run on every
    machine tries the same inputs and a failure found once is found again. No example
    database is read or written, and a failure prints its reproduction blob
    (``@reproduce_failure``). 60 examples a test (``IMPEP_HYPOTHESIS_EXAMPLES`` changes it),
    sized for the 2-core CI machine.
``impep-dev``
    Random search for local exploration: fresh inputs each run, the example database under
    ``.hypothesis/`` replays past failures first, blobs printed. For example
    ``IMPEP_HYPOTHESIS_PROFILE=impep-dev IMPEP_HYPOTHESIS_EXAMPLES=1000 .venv/bin/pytest
    tests/models``.

Hypothesis's own built-in ``ci`` profile is left as it is (it is the parent of ``impep``).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

_EXAMPLES = int(os.environ.get("IMPEP_HYPOTHESIS_EXAMPLES", "60"))
_PROFILES = ("impep", "impep-dev")

settings.register_profile(
    "impep",
    parent=settings.get_profile("ci"),
    max_examples=_EXAMPLES,
    derandomize=True,
    database=None,
    print_blob=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "impep-dev",
    parent=settings.get_profile("default"),  # the database on, whatever CI variable is set
    max_examples=_EXAMPLES,
    derandomize=False,
    print_blob=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

_CHOSEN = os.environ.get("IMPEP_HYPOTHESIS_PROFILE", "impep")
if _CHOSEN not in _PROFILES:
    raise ValueError(f"IMPEP_HYPOTHESIS_PROFILE must be one of {_PROFILES}, got {_CHOSEN!r}")
settings.load_profile(_CHOSEN)


def _plain(value):
    """A recorded property as plain Python values (NumPy scalars and arrays converted)."""
    if hasattr(value, "tolist") and callable(value.tolist):  # NumPy scalars and arrays
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """pytest-xdist sends reports through execnet, which serialises plain values only."""
    outcome = yield
    report = outcome.get_result()
    report.user_properties = [(name, _plain(value)) for name, value in report.user_properties]


def _pulseaudio():
    """tests/_pulseaudio.py, imported once by its path (the test folders are not packages)."""
    name = "impep_tests_pulseaudio"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, Path(__file__).resolve().with_name("_pulseaudio.py"))
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


# a private PulseAudio server (null sink ``impep_null``, its monitor the default source)
# reached by this process's PortAudio through ALSA's ``pulse`` device; a skip with the reason
# where it cannot be set up (tests/hardware, tests/experiments/presentation)
pulse_audio = pytest.fixture(scope="module", name="pulse_audio")(_pulseaudio().serve)
