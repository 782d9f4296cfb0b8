"""Independent fits in parallel through dask.distributed (a local cluster or a scheduler).

Per-subject fits (:mod:`impep.analysis.fit`, :mod:`impep.analysis.gaze`) are independent jobs, each
seeded
from its own child of one :class:`numpy.random.SeedSequence`, so running them serially, on a
``LocalCluster`` or on a remote cluster gives identical results. :func:`map_jobs` is the one
place that chooses how.

Examples
--------
>>> map_jobs(abs, [-1, 2, -3], scheduler="serial")
[1, 2, 3]
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from typing import Any

from impep.models.errors import ConfigError

__all__ = ["ADDRESS_SCHEMES", "LOCAL", "SERIAL", "map_jobs", "resolve_scheduler"]

SERIAL = "serial"
LOCAL = "local"


#: Transports of a dask scheduler address ``scheme://host:port`` that :func:`map_jobs` accepts.
ADDRESS_SCHEMES = ("tcp", "tls", "ucx", "ws", "wss")

_ADDRESS = re.compile(r"^(?P<scheme>[a-z]+)://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):"
                      r"(?P<port>[0-9]{1,5})$")


def resolve_scheduler(scheduler: str | None, n_jobs: int) -> str:
    """The scheduler :func:`map_jobs` will use.

    ``None`` means a ``LocalCluster`` when there are at least two jobs and two CPUs, else
    serial; ``"serial"``, ``"local"`` and a scheduler address ``scheme://host:port``
    (``"tcp://host:8786"``; schemes :data:`ADDRESS_SCHEMES`) are taken as given.

    Raises
    ------
    ConfigError
        For anything else (a typo such as ``"locall"``, an address without its scheme or
        port), naming the choices.

    Examples
    --------
    >>> resolve_scheduler("tcp://10.0.0.5:8786", 4)
    'tcp://10.0.0.5:8786'
    >>> try:
    ...     resolve_scheduler("locall", 4)
    ... except ConfigError as error:
    ...     print(str(error).split("host:port ")[1])
    (scheme tcp, tls, ucx, ws or wss), got 'locall'
    """
    if scheduler is None:
        return LOCAL if n_jobs >= 2 and (os.cpu_count() or 1) >= 2 else SERIAL
    if scheduler in (SERIAL, LOCAL):
        return scheduler
    match = _ADDRESS.match(scheduler) if isinstance(scheduler, str) else None
    if (match is None or match["scheme"] not in ADDRESS_SCHEMES
            or not 0 < int(match["port"]) < 65536):
        raise ConfigError(
            "scheduler must be 'serial', 'local' or a dask scheduler address "
            f"scheme://host:port (scheme {', '.join(ADDRESS_SCHEMES[:-1])} or "
            f"{ADDRESS_SCHEMES[-1]}), got {scheduler!r}")
    return scheduler


def map_jobs(fn: Callable[[Any], Any], jobs: Sequence[Any], *, scheduler: str | None = None,
             n_workers: int | None = None,
             progress: Callable[[int, int], None] | None = None) -> list[Any]:
    """``[fn(job) for job in jobs]``, serially or on dask workers, in the order of ``jobs``.

    Parameters
    ----------
    fn : callable
        A picklable function of one job (module-level; cloudpickle handles closures too).
    jobs : sequence
        The jobs (picklable).
    scheduler : str or None
        ``"serial"``, ``"local"`` (a ``LocalCluster`` of processes with one thread each, closed
        afterwards) or the address of a running dask scheduler; ``None``: see
        :func:`resolve_scheduler`.
    n_workers : int or None
        Workers of a local cluster (default ``min(len(jobs), os.cpu_count())``).
    progress : callable or None
        ``progress(done, total)`` after each finished job.

    Returns
    -------
    list
        Results in job order.

    Raises
    ------
    ConfigError
        If ``scheduler`` is not one of the choices of :func:`resolve_scheduler`, the scheduler
        cannot be reached (or dask refuses its address), or ``n_workers`` < 1.
    """
    jobs = list(jobs)
    how = resolve_scheduler(scheduler, len(jobs))
    if how == SERIAL or not jobs:
        results = []
        for n, job in enumerate(jobs, start=1):
            results.append(fn(job))
            if progress is not None:
                progress(n, len(jobs))
        return results
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if how == LOCAL:
        workers = min(len(jobs), os.cpu_count() or 1) if n_workers is None else int(n_workers)
        if workers < 1:
            raise ConfigError(f"n_workers must be >= 1, got {n_workers}")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(how, timeout="10s")
        except (OSError, ValueError, TypeError) as exc:  # dask: ValueError for a bad address
            raise ConfigError(f"cannot reach the dask scheduler at {how!r}: {exc}") from exc
    try:
        futures = client.map(fn, jobs, pure=False)
        index = {future.key: n for n, future in enumerate(futures)}
        results: list[Any] = [None] * len(jobs)
        for done, future in enumerate(as_completed(futures), start=1):
            results[index[future.key]] = future.result()
            if progress is not None:
                progress(done, len(jobs))
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
