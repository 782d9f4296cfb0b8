"""Fixtures of the hardware tests: a private PulseAudio server for the real audio path."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def _pulseaudio():
    """tests/_pulseaudio.py, imported once by its path (the test folders are not packages)."""
    name = "impep_tests_pulseaudio"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, Path(__file__).resolve().parents[1] / "_pulseaudio.py")
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


# a private PulseAudio server (null sink ``impep_null``, its monitor the default source)
# reached by this process's PortAudio through ALSA's ``pulse`` device; a skip with the reason
# where it cannot be set up
pulse_audio = pytest.fixture(scope="module", name="pulse_audio")(_pulseaudio().serve)
