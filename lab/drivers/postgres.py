"""A throwaway PostgreSQL server for tests and benchmarks: ``initdb`` + ``pg_ctl`` from
Debian's ``postgresql`` package (``/usr/lib/postgresql/*/bin``) in a temporary directory, on a
free loopback port with its unix socket in that directory, trust authentication.

    with PostgresCluster.start() as pg:
        url = pg.create_database("irfix")   # postgresql://irfix@127.0.0.1:PORT/irfix

As root it runs the server as the ``postgres`` user (``runuser -u postgres --``; initdb
refuses root). ``PostgresUnavailableError`` says why it cannot start (no binaries, no user).
"""

from __future__ import annotations

import contextlib
import glob
import logging
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

log = logging.getLogger(__name__)

SUPERUSER = "irfix"


class PostgresUnavailableError(RuntimeError):
    """No PostgreSQL server can be started here (the message says why)."""


def server_bin() -> Path:
    """The newest ``/usr/lib/postgresql/*/bin`` holding initdb and pg_ctl."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                   key=lambda p: int(Path(p).parent.parent.name)
                   if Path(p).parent.parent.name.isdigit() else 0)
    if not found:
        raise PostgresUnavailableError("no PostgreSQL server binaries under "
                                       "/usr/lib/postgresql/*/bin (Debian package "
                                       "'postgresql', see .ci/debian-packages.txt)")
    return Path(found[-1]).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class PostgresCluster:
    """A running throwaway server (``stop`` removes it)."""

    bin: Path
    root: Path
    port: int
    as_user: str | None

    @classmethod
    def start(cls, *, fsync: bool = True, timeout_s: float = 60.0) -> PostgresCluster:
        """initdb and start a server; ``fsync=False`` trades durability of the server itself
        for speed (tests: the processes killed are the replicas, not PostgreSQL)."""
        bin_dir = server_bin()
        as_user = None
        if os.geteuid() == 0:
            if shutil.which("runuser") is None:
                raise PostgresUnavailableError("running as root without runuser(1)")
            try:
                pwd.getpwnam("postgres")
            except KeyError as exc:
                raise PostgresUnavailableError("running as root and there is no 'postgres' "
                                               "user to run initdb as") from exc
            as_user = "postgres"
        root = Path(tempfile.mkdtemp(prefix="irfix-pg-"))
        if as_user is not None:
            shutil.chown(root, as_user)
        cluster = cls(bin_dir, root, _free_port(), as_user)
        try:
            cluster._run("initdb", "-D", str(root / "data"), "-A", "trust", "-U", SUPERUSER,
                         "-E", "UTF8", "--no-sync", timeout_s=timeout_s)
            options = (f"-p {cluster.port} -k {root} -c listen_addresses=127.0.0.1 "
                       f"-c fsync={'on' if fsync else 'off'} -c max_connections=200")
            cluster._run("pg_ctl", "-D", str(root / "data"), "-o", options,
                         "-l", str(root / "server.log"), "-w", "-t", str(int(timeout_s)),
                         "start", timeout_s=timeout_s + 10)
        except BaseException:
            cluster.stop()
            raise
        log.info("PostgreSQL %s on port %d (%s)", bin_dir.parent.name, cluster.port, root)
        return cluster

    def _run(self, tool: str, *args: str, timeout_s: float) -> None:
        cmd = [str(self.bin / tool), *args]
        if self.as_user is not None:
            cmd = ["runuser", "-u", self.as_user, "--", *cmd]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                             cwd=self.root)
        if out.returncode != 0:
            raise PostgresUnavailableError(f"{tool} failed ({out.returncode}): "
                                           f"{(out.stderr or out.stdout).strip()[-2000:]}")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        """A new empty database; its URL."""
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def stop(self) -> None:
        """Stop the server at once and delete its files."""
        if (self.root / "data" / "postmaster.pid").exists():
            with contextlib.suppress(PostgresUnavailableError, subprocess.TimeoutExpired):
                self._run("pg_ctl", "-D", str(self.root / "data"), "-m", "immediate", "-w",
                          "stop", timeout_s=60)
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> PostgresCluster:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
