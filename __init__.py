"""impep: Bayesian cognitive models of 3D structure and motion perception (Ferreira 2010).

One import name, six subpackages in dependency order (DESIGN sec. 2): :mod:`impep.models` (the
one Bayesian library), :mod:`impep.stimuli`, :mod:`impep.hardware`, :mod:`impep.analysis`,
:mod:`impep.reports` and :mod:`impep.experiments` (protocols, trial runner, presentation,
session data and the ``impep`` command line). A package imports only packages before it.

Importing :mod:`impep` itself loads nothing heavy: each subpackage is imported when asked for
(``import impep.models.bvm``).

Examples
--------
>>> import impep
>>> impep.version() == impep.__version__
True
"""

from __future__ import annotations

import platform
import re
from importlib import resources
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _distribution_version

__all__ = ["KEY_DISTRIBUTIONS", "__version__", "environment", "lock_mismatches",
           "locked_versions", "version"]

#: The distributions whose versions shape impep's numbers, in the order they are reported.
KEY_DISTRIBUTIONS = (
    "numpy", "scipy", "pandas", "statsmodels", "pingouin", "emcee", "arviz", "jax", "jaxlib",
    "numba", "opencv-python-headless", "pydantic", "matplotlib", "dask", "distributed",
    "rerun-sdk", "sounddevice", "pyserial", "pyusb", "hidapi",
)

#: The lock file: every distribution ``make`` installs, pinned (``make lock`` regenerates it).
LOCK_FILE = "constraints.txt"


def version() -> str:
    """The installed version of the ``impep`` distribution.

    Returns
    -------
    str
        The version recorded by the installer (``pip install``), or ``"0+unknown"`` when the
        source tree is imported without being installed.
    """
    try:
        return _distribution_version("impep")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


def environment() -> dict[str, str]:
    """The Python, the platform and the installed versions of :data:`KEY_DISTRIBUTIONS`.

    What every dataset's plan and every fit's ``fit.json`` record as their provenance, so that
    a number can be traced to the library versions that computed it.

    Returns
    -------
    dict
        ``{"python": "3.11.7", "platform": "Linux-...-x86_64", "impep": "0.1.0",
        "numpy": "2.4.1", ...}``; a distribution that is not installed is ``"not installed"``.

    Examples
    --------
    >>> env = environment()
    >>> env["impep"] == version() and list(env)[3:] == list(KEY_DISTRIBUTIONS)
    True
    """
    found = {"python": platform.python_version(), "platform": platform.platform(),
             "impep": version()}
    for name in KEY_DISTRIBUTIONS:
        try:
            found[name] = _distribution_version(name)
        except PackageNotFoundError:
            found[name] = "not installed"
    return found


def locked_versions() -> dict[str, str]:
    """The versions pinned in the shipped lock file (``name==version`` lines of
    ``constraints.txt``), keyed by the normalised distribution name; empty when the file is
    missing (an installation without it)."""
    try:
        text = (resources.files(__name__) / LOCK_FILE).read_text(encoding="utf-8")
    except (FileNotFoundError, ModuleNotFoundError, OSError):
        return {}
    pins = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, _, pinned = line.partition("==")
            pins[_normalised(name)] = pinned.split(";", 1)[0].strip()
    return pins


def lock_mismatches() -> list[tuple[str, str, str]]:
    """``(distribution, locked, installed)`` for every pin of the lock file that the installed
    environment does not match (``installed`` is ``"not installed"`` when it is missing)."""
    out = []
    for name, pinned in sorted(locked_versions().items()):
        try:
            installed = _distribution_version(name)
        except PackageNotFoundError:
            installed = "not installed"
        if installed != pinned:
            out.append((name, pinned, installed))
    return out


def _normalised(name: str) -> str:
    """PEP 503 normalisation: ``Opencv_Python.Headless`` -> ``opencv-python-headless``."""
    return re.sub(r"[-_.]+", "-", name.strip()).lower()


__version__ = version()
