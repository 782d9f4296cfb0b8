"""Timing helpers shared by the ``frontends``, ``sensors`` and ``vr`` benchmark modules.

Private (the leading underscore keeps :func:`impep.reports.bench.available_groups` from listing it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

__all__ = ["cpu_ms", "wall_ms"]


def cpu_ms(run: Callable[[], Any], repeats: int = 5) -> float:
    """CPU time of one call of ``run`` in ms (process time of all threads, mean of ``repeats``).

    Reported beside the harness's wall-clock medians: on a machine shared with other work the
    wall time includes waiting for a core, the CPU time does not.

    Examples
    --------
    >>> cpu_ms(lambda: sum(range(1000)), repeats=2) >= 0.0
    True
    """
    run()
    start = time.process_time()
    for _ in range(repeats):
        run()
    return 1e3 * (time.process_time() - start) / repeats


def wall_ms(run: Callable[[], Any], repeats: int = 5) -> float:
    """Median wall time of one call of ``run`` in ms (after one warm-up call).

    Examples
    --------
    >>> wall_ms(lambda: None, repeats=3) < 1.0
    True
    """
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    times.sort()
    return 1e3 * times[len(times) // 2]
