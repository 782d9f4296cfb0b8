"""impep's own error types.

Every error that bad input can cause is one of these, and its message names the field, the
value and the allowed range (or says how to fix it). The ``impep`` CLI prints the message on
one line of stderr, without a traceback, and exits with status 2.

Examples
--------
>>> from impep.models.errors import ConfigError, check_range
>>> check_range("n_distance", 0, low=1)
Traceback (most recent call last):
...
impep.models.errors.ConfigError: n_distance must be >= 1, got 0
"""

from __future__ import annotations

import math

__all__ = [
    "ImpepError",
    "ConfigError",
    "ProtocolError",
    "DeviceError",
    "DataError",
    "check_range",
]


class ImpepError(Exception):
    """Base class of every error impep raises on purpose."""


class ConfigError(ImpepError, ValueError):
    """A configuration or argument value is invalid (names the field, value and range)."""


class ProtocolError(ImpepError, ValueError):
    """A protocol file is invalid (names the file, the field and the reason)."""


class DeviceError(ImpepError, OSError):
    """A device failed: missing, no permission, timeout, corrupt stream.

    Parameters
    ----------
    message : str
        What happened and how to fix it.
    code : int or None
        The raw error code of the backend (libusb, hidapi, PortAudio, errno), kept unchanged.
    device : str or None
        Which device (kind and address), when known.
    """

    def __init__(self, message: str, *, code: int | None = None, device: str | None = None):
        super().__init__(message)
        self.code = code
        self.device = device

    def __str__(self) -> str:
        text = super().__str__()
        parts = []
        if self.device:
            parts.append(f"device {self.device}")
        if self.code is not None:
            parts.append(f"code {self.code}")
        return f"{text} ({', '.join(parts)})" if parts else text


class DataError(ImpepError, OSError):
    """Recorded data is missing or malformed (names the file and, where known, the line)."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None):
        location = ""
        if path is not None:
            location = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(f"{location}{message}")
        self.path = path
        self.line = line


def check_range(
    field: str,
    value: float,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    error: type[ImpepError] = ConfigError,
) -> float:
    """Return ``value`` if it is finite and inside the range, else raise ``error``.

    Parameters
    ----------
    field : str
        Name of the field, as the user wrote it.
    value : float
        The value to check.
    low, high : float or None
        Bounds; ``None`` means unbounded on that side.
    low_inclusive, high_inclusive : bool
        Whether each bound is allowed.
    error : type
        The error class raised (a subclass of :class:`ImpepError`).

    Returns
    -------
    float
        ``value`` unchanged.

    Raises
    ------
    ImpepError
        ``error`` with a message naming the field, the value and the allowed range.
    """
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise error(f"{field} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise error(f"{field} must be finite, got {value!r}")
    if low is not None:
        if low_inclusive and number < low:
            raise error(f"{field} must be >= {low:g}, got {value!r}")
        if not low_inclusive and number <= low:
            raise error(f"{field} must be > {low:g}, got {value!r}")
    if high is not None:
        if high_inclusive and number > high:
            raise error(f"{field} must be <= {high:g}, got {value!r}")
        if not high_inclusive and number >= high:
            raise error(f"{field} must be < {high:g}, got {value!r}")
    return value
