"""A throw-away PostgreSQL server for the study tests, on 127.0.0.1 and a Unix socket.

``running_postgres(base)`` runs Debian's ``initdb`` (trust authentication for local
connections only) into a temporary folder, starts ``postgres`` listening on 127.0.0.1 at
a free port and on a socket in that folder, waits until it accepts connections and stops
it afterwards (``pg_ctl stop -m immediate``). As root, the server runs as the
``postgres`` user through ``runuser`` (PostgreSQL refuses to run as root).
``postgres_missing()`` gives the reason to skip when that is not possible.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from tests.conftest import free_port

__all__ = ["BIN", "postgres_missing", "running_postgres"]

def _bin() -> Path:
    """``$MRC_PG_BIN``, else the newest Debian PostgreSQL installed (``/usr/lib/postgresql``)."""
    if os.environ.get("MRC_PG_BIN"):
        return Path(os.environ["MRC_PG_BIN"])
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"),
                   key=lambda p: int(p.parts[-3]) if p.parts[-3].isdigit() else 0)
    return found[-1].parent if found else Path("/usr/lib/postgresql/15/bin")


BIN = _bin()


def _as_user() -> list[str]:
    if os.geteuid() != 0:
        return []
    return ["runuser", "-u", "postgres", "--"]


def postgres_missing() -> str | None:
    """Why the PostgreSQL tests cannot run here, or None when they can."""
    if os.environ.get("MRC_SKIP_POSTGRES") == "1":
        return "MRC_SKIP_POSTGRES=1 is set"
    for tool in ("initdb", "pg_ctl", "postgres"):
        if not (BIN / tool).is_file():
            return (f"PostgreSQL is not installed ({BIN / tool}; Debian package "
                    "'postgresql', 'make postgres' as root)")
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root without a 'postgres' user to run the server as"
        if shutil.which("runuser") is None:
            return "running as root without runuser to start the server as 'postgres'"
    return None


@contextlib.contextmanager
def running_postgres(*, timeout_s: float = 60.0) -> Iterator[str]:
    """Start a server; yield the URL of its ``postgres`` database (user ``postgres``)."""
    why = postgres_missing()
    if why:
        raise RuntimeError(why)
    base = Path(tempfile.mkdtemp(prefix="mrc-pg-"))
    as_user = _as_user()
    if as_user:
        pw = pwd.getpwnam("postgres")
        os.chown(base, pw.pw_uid, pw.pw_gid)
    data = base / "data"
    log = base / "server.log"
    port = free_port()
    try:
        subprocess.run([*as_user, str(BIN / "initdb"), "-D", str(data), "-U", "postgres",
                        "--auth=trust", "--encoding=UTF8", "--no-sync"],
                       check=True, capture_output=True, timeout=120)
        opts = (f"-c listen_addresses=127.0.0.1 -p {port} -k {base} -c fsync=off "
                "-c max_connections=60")
        subprocess.run([*as_user, str(BIN / "pg_ctl"), "-D", str(data), "-l", str(log),
                        "-o", opts, "-w", "-t", str(int(timeout_s)), "start"],
                       check=True, capture_output=True, timeout=timeout_s + 10)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    tail = log.read_text()[-2000:]
                    raise RuntimeError(f"PostgreSQL did not listen: {tail}") from None
                time.sleep(0.2)
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    except subprocess.CalledProcessError as exc:
        raise RuntimeError(f"PostgreSQL did not start: {exc.stderr!r} "
                           f"{log.read_text()[-2000:] if log.exists() else ''}") from None
    finally:
        subprocess.run([*as_user, str(BIN / "pg_ctl"), "-D", str(data), "-m", "immediate",
                        "stop"], capture_output=True, timeout=60, check=False)
        shutil.rmtree(base, ignore_errors=True)
