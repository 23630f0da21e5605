"""The fleet's database: Debian's PostgreSQL, run by `make serve-fleet` with its data under ``data/``, or a
server given by URL, checked before anything starts.

The local server is ``postgres`` itself as a child of this process (``flows.serve.spawn``: its own process
group, SIGTERM should this process die), on 127.0.0.1 only, unix sockets off. PostgreSQL refuses to run
as root, so as root it runs as the ``postgres`` system user (the data folder is handed to that user).
Authentication is ``trust`` on loopback: a local set-up, not a production one (docs/DEPLOY.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import pwd
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

from flows.serve import spawn, stop
from rephoto.errors import DatabaseError

DB_USER = "prefect"
DB_NAME = "prefect"
START_TIMEOUT_S = 60.0
CHECK_TIMEOUT_S = 5.0
STOP_S = 15.0


def _pg_bin(name: str) -> str:
    """A PostgreSQL program: on PATH, else Debian's versioned folder."""
    found = shutil.which(name)
    if found:
        return found
    for d in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (d / name).is_file():
            return str(d / name)
    raise DatabaseError(f"PostgreSQL's {name} is not installed (Debian: apt-get install postgresql)")


def _run_as() -> str | None:
    """The user the server runs as: ``postgres`` when this process is root, else this user (None)."""
    if os.geteuid() != 0:
        return None
    try:
        pwd.getpwnam("postgres")
    except KeyError:
        raise DatabaseError("running as root, and there is no 'postgres' user to run PostgreSQL as") from None
    return "postgres"


def asyncpg_url(port: int, host: str = "127.0.0.1") -> str:
    return f"postgresql+asyncpg://{DB_USER}@{host}:{port}/{DB_NAME}"


def _plain(url: str) -> str:
    """The URL as asyncpg reads it (without SQLAlchemy's driver suffix)."""
    return url.replace("postgresql+asyncpg://", "postgresql://", 1)


def check_database(url: str, timeout_s: float = CHECK_TIMEOUT_S) -> None:
    """DatabaseError unless the PostgreSQL server at ``url`` answers a query within ``timeout_s``."""
    import asyncpg

    async def ping() -> None:
        conn = await asyncpg.connect(_plain(url), timeout=timeout_s)
        try:
            await conn.fetchval("SELECT 1")
        finally:
            await conn.close()

    try:
        asyncio.run(asyncio.wait_for(ping(), timeout_s + 1.0))
    except (OSError, TimeoutError, asyncpg.PostgresError, asyncpg.InterfaceError) as e:
        safe = url.split("@", 1)[-1]  # never print a password
        raise DatabaseError(f"database {safe} does not answer ({type(e).__name__}: {e})") from None


def _initdb(data: Path, user: str | None) -> None:
    data.mkdir(parents=True, exist_ok=True)
    if user is not None:
        shutil.chown(data, user, user)
        if subprocess.run(["test", "-w", str(data)], user=user, timeout=10).returncode != 0:
            raise DatabaseError(f"PostgreSQL runs as user {user}, which cannot reach {data} (a folder above it is "
                                "closed to others): set REPHOTO_DATA to a folder it can reach, or run as another user")
    data.chmod(0o700)
    cmd = [_pg_bin("initdb"), "-D", str(data), "-U", DB_USER, "--auth=trust", "-E", "UTF8"]
    res = subprocess.run(cmd, user=user, capture_output=True, text=True, timeout=120)
    if res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
        raise DatabaseError(f"initdb {data} failed: {tail[0]}")


def _create_db(port: int, deadline: float, proc: subprocess.Popen) -> None:
    """Wait for the server to answer, then create the database if it is missing."""
    import asyncpg

    async def create() -> None:
        conn = await asyncpg.connect(f"postgresql://{DB_USER}@127.0.0.1:{port}/postgres", timeout=5)
        try:
            if not await conn.fetchval("SELECT 1 FROM pg_database WHERE datname = $1", DB_NAME):
                await conn.execute(f'CREATE DATABASE "{DB_NAME}"')
        finally:
            await conn.close()

    while True:
        try:
            asyncio.run(create())
            return
        except (OSError, asyncpg.CannotConnectNowError, asyncpg.InterfaceError):
            if proc.poll() is not None:
                raise DatabaseError(f"PostgreSQL exited ({proc.returncode}) before it answered on port {port}") \
                    from None
            if time.monotonic() > deadline:
                raise DatabaseError(f"PostgreSQL on port {port} did not start within {START_TIMEOUT_S:g} s") from None
            time.sleep(0.3)


@contextlib.contextmanager
def local_postgres(data: Path, port: int, log: Path | None = None) -> Iterator[str]:
    """A PostgreSQL server on 127.0.0.1:``port`` with its cluster in ``data`` (made on first use); yields
    its asyncpg URL and stops it (SIGTERM, then SIGKILL after STOP_S) on exit."""
    user = _run_as()
    if not (data / "PG_VERSION").is_file():
        _initdb(data, user)
    cmd = [_pg_bin("postgres"), "-D", str(data), "-p", str(port), "-c", "listen_addresses=127.0.0.1",
           "-c", "unix_socket_directories=", "-c", "max_connections=200"]
    out = open(log, "ab") if log is not None else subprocess.DEVNULL  # noqa: SIM115 - closed below
    proc = spawn(cmd, dict(os.environ), user=user, stdout=out, stderr=subprocess.STDOUT)
    try:
        _create_db(port, time.monotonic() + START_TIMEOUT_S, proc)
        yield asyncpg_url(port)
    finally:
        stop(proc, STOP_S)
        if out is not subprocess.DEVNULL:
            out.close()
