"""A throwaway PostgreSQL server for the tests that need one (``lab.drivers.postgres``):
skipped, saying why, where the server binaries (Debian's ``postgresql``) are absent."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest

from lab.drivers.postgres import PostgresCluster, PostgresUnavailableError

_names = itertools.count()


def running_cluster() -> Iterator[PostgresCluster]:
    """A server for a module-scoped fixture (fsync off: the processes killed are the
    replicas, never PostgreSQL); skips when none can start."""
    pytest.importorskip("psycopg", reason="psycopg (the test extra) is not installed")
    try:
        cluster = PostgresCluster.start(fsync=False)
    except PostgresUnavailableError as exc:
        pytest.skip(f"no PostgreSQL server: {exc}")
    with cluster:
        yield cluster


def new_database(cluster: PostgresCluster) -> str:
    """The URL of a new empty database on ``cluster``."""
    return cluster.create_database(f"t{next(_names)}")
