"""Host clock and deadlines shared by the real device drivers.

Every real driver stamps its samples with a :class:`impep.hardware.interfaces.Clock`; by default the
host's monotonic clock (``time.monotonic``, seconds, never jumps with wall-clock changes), so
samples of different devices on one host are comparable. A :class:`Deadline` turns a driver's
``timeout`` argument into the remaining time of each blocking call, so that no driver call
blocks longer than it was told (DESIGN sec. 7).

Examples
--------
>>> clock = MonotonicClock()
>>> t0 = clock.now(); t1 = clock.now()
>>> t1 >= t0
True
>>> d = Deadline(0.0, clock=clock)
>>> d.expired(), d.remaining()
(True, 0.0)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from impep.models.errors import check_range

from .interfaces import Clock

__all__ = ["Deadline", "MonotonicClock"]


class MonotonicClock:
    """The host's monotonic clock in seconds (``time.monotonic``)."""

    def now(self) -> float:
        """Current time, seconds."""
        return time.monotonic()


@dataclass
class Deadline:
    """A point in time ``timeout`` seconds from creation on ``clock``.

    Parameters
    ----------
    timeout : float
        Seconds from now, >= 0.
    clock : Clock or None
        Time source; the host monotonic clock when None.
    """

    timeout: float
    clock: Clock | None = None
    _end: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        check_range("timeout", self.timeout, low=0.0)
        if self.clock is None:
            self.clock = MonotonicClock()
        self._end = self.clock.now() + float(self.timeout)

    def remaining(self) -> float:
        """Seconds left, never negative."""
        return max(0.0, self._end - self.clock.now())

    def expired(self) -> bool:
        """True once the deadline has passed."""
        return self.remaining() <= 0.0
