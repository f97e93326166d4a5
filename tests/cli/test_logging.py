"""Quiet by default: Prefect and Dask (also in Dask worker processes) log warnings only unless -v."""

from __future__ import annotations

import logging
import os

import pytest

from selfgeom.cli import _quiet_libraries

_ENV = ("PREFECT_LOGGING_LEVEL", "DASK_LOGGING__DISTRIBUTED", "PREFECT_SERVER_ANALYTICS_ENABLED")
_LOGGERS = ("distributed", "prefect", "httpx", "httpcore")


@pytest.fixture
def restored(monkeypatch) -> None:
    """The environment and logger levels this test changes are put back afterwards."""
    for var in _ENV:
        monkeypatch.setenv(var, "")  # recorded first, so the teardown undoes what _quiet_libraries sets
        monkeypatch.delenv(var)
    for name in _LOGGERS:
        monkeypatch.setattr(logging.getLogger(name), "level", logging.getLogger(name).level)


@pytest.mark.usefixtures("restored")
@pytest.mark.parametrize(("verbose", "level"), [(0, "WARNING"), (1, "INFO"), (2, "DEBUG")])
def test_library_log_levels_follow_verbosity(monkeypatch, verbose: int, level: str) -> None:
    import dask.config

    _quiet_libraries(verbose)
    assert os.environ["PREFECT_LOGGING_LEVEL"] == level
    assert logging.getLogger("distributed").level == logging.getLevelName(level)
    dask.config.refresh()  # what a Dask worker process reads from the environment it inherits
    try:
        assert dask.config.get("logging.distributed") == level.lower()
    finally:
        monkeypatch.delenv("DASK_LOGGING__DISTRIBUTED")
        dask.config.refresh()


@pytest.mark.usefixtures("restored")
def test_a_users_own_setting_wins(monkeypatch) -> None:
    monkeypatch.setenv("PREFECT_LOGGING_LEVEL", "ERROR")
    monkeypatch.setenv("DASK_LOGGING__DISTRIBUTED", "error")
    _quiet_libraries(1)
    assert os.environ["PREFECT_LOGGING_LEVEL"] == "ERROR" and os.environ["DASK_LOGGING__DISTRIBUTED"] == "error"
