"""Tests of analysis.parallel: scheduler choices and the errors of a bad one."""

from __future__ import annotations

import pytest

from impep.analysis.parallel import map_jobs, resolve_scheduler
from impep.models.errors import ConfigError


@pytest.mark.parametrize("scheduler", ["serial", "local", "tcp://127.0.0.1:8786",
                                       "tls://scheduler.lab:8786", "tcp://[::1]:8786"])
def test_valid_schedulers_are_kept(scheduler):
    assert resolve_scheduler(scheduler, 3) == scheduler


@pytest.mark.parametrize("scheduler", ["foo", "locall", "Serial", "", "127.0.0.1:8786",
                                       "tcp://127.0.0.1", "tcp://host:99999", "http://h:80",
                                       "tcp://host:8786/path", 8786])
def test_a_mistyped_scheduler_is_a_config_error_naming_the_choices(scheduler):
    """'--scheduler foo' reached dask's Client, whose ValueError ('missing
    port number in address') was a traceback with exit status 1."""
    with pytest.raises(ConfigError, match="'serial', 'local' or a dask scheduler address"):
        resolve_scheduler(scheduler, 3)
    with pytest.raises(ConfigError, match="scheme://host:port"):
        map_jobs(abs, [-1, 2], scheduler=scheduler)


def test_dask_refusing_an_address_is_a_config_error(monkeypatch):
    import dask.distributed  # map_jobs imports Client from here

    def refuse(address, **_):
        raise ValueError(f"missing port number in address {address!r}")

    monkeypatch.setattr(dask.distributed, "Client", refuse)
    with pytest.raises(ConfigError, match="cannot reach the dask scheduler.*missing port"):
        map_jobs(abs, [-1, 2], scheduler="tcp://127.0.0.1:8786")
    assert map_jobs(abs, [-1, 2], scheduler="serial") == [1, 2]
