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

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _distribution_version

__all__ = ["__version__", "version"]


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


__version__ = version()
