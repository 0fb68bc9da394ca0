"""A throwaway PostgreSQL server for the tests and the sync benchmark: Debian's server
binaries (``/usr/lib/postgresql/<version>/bin``), a cluster in a temporary directory,
reachable on a Unix socket only (no TCP), trust authentication, no fsync (it is thrown
away, and the tests kill the server, never the machine). As root it runs as the
``postgres`` user (initdb refuses root). With ``tls`` (a certificate and its key) it also
listens on 127.0.0.1, on a free port, for TLS connections only — a connection without TLS
is rejected — as a line's server that demands ``sslmode`` would.

Not for production: a station's central store is the line's own PostgreSQL.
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
from pathlib import Path

import psycopg

PORT = 5432  # the socket file's name (.s.PGSQL.5432); no TCP port is opened
SUPERUSER = "rig_admin"


class ClusterError(RuntimeError):
    pass


def server_binaries() -> Path:
    """The newest installed server's bin directory."""
    found = sorted(
        Path("/usr/lib/postgresql").glob("*/bin/initdb"),
        key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit() else 0,
    )
    if not found:
        raise ClusterError(
            "no PostgreSQL server binaries under /usr/lib/postgresql/*/bin: "
            "install Debian's postgresql package (apt-get install postgresql)"
        )
    return found[-1].parent


class Cluster:
    def __init__(self, base: Path | None = None, *, tls: tuple[Path, Path] | None = None) -> None:
        """``tls``: (certificate, key) PEM files to serve TLS on 127.0.0.1 with."""
        self.bin = server_binaries()
        self.base = Path(base or tempfile.mkdtemp(prefix="rig-pg-"))
        self.data = self.base / "data"
        self.socket_dir = self.base / "socket"
        self.log = self.base / "server.log"
        self.tls = tls
        self.port = _free_port() if tls else PORT
        self._owner: tuple[int, int] | None = None
        self._as: list[str] = []
        if os.geteuid() == 0:
            user = _unprivileged_user()
            self._as = ["runuser", "-u", user, "--"]
            self._owner = pwd.getpwnam(user).pw_uid, pwd.getpwnam(user).pw_gid
            os.chown(self.base, *self._owner)
        self.socket_dir.mkdir(mode=0o755)
        if self._owner:
            os.chown(self.socket_dir, *self._owner)

    def _run(self, *args: str, timeout_s: float = 60) -> None:
        out = subprocess.run(
            [*self._as, *args], capture_output=True, text=True, timeout=timeout_s, cwd=self.base
        )
        if out.returncode != 0:
            raise ClusterError(f"{' '.join(args[:2])} failed: {out.stderr or out.stdout}")

    def init(self) -> Cluster:
        self._run(
            str(self.bin / "initdb"), "-D", str(self.data), "-U", SUPERUSER, "--auth=trust",
            "--encoding=UTF8", "--locale=C", "--no-sync",
        )  # fmt: skip
        if self.tls:
            # the server reads its key only if no one else can; TCP without TLS is refused
            for name, source in zip(("server.crt", "server.key"), self.tls, strict=True):
                target = self.data / name
                shutil.copyfile(source, target)
                target.chmod(0o600)
                if self._owner:
                    os.chown(target, *self._owner)
            (self.data / "pg_hba.conf").write_text(
                "local all all trust\n"
                "hostssl all all 127.0.0.1/32 trust\n"
                "hostnossl all all 127.0.0.1/32 reject\n"
            )
        return self

    def start(self) -> Cluster:
        listen = "127.0.0.1 -c ssl=on" if self.tls else ""
        settings = (
            f"-k {self.socket_dir} -p {self.port} -c listen_addresses={listen}"
            " -c max_connections=40"
            # a killed server keeps what it committed (the OS is never killed here)
            " -c fsync=off -c full_page_writes=off"
        )
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-w",
                  "-t", "60", "-o", settings, "start", timeout_s=90)  # fmt: skip
        return self

    def kill(self) -> None:
        """Stop as a crash would: every server process aborted, recovery at the next start."""
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w",
                  "stop")  # fmt: skip

    def stop(self) -> None:
        with contextlib.suppress(ClusterError, subprocess.TimeoutExpired):
            self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop")

    def remove(self) -> None:
        self.stop()
        shutil.rmtree(self.base, ignore_errors=True)

    def url(self, dbname: str = "postgres", password: str | None = None) -> str:
        """A libpq URL to ``dbname`` over the socket (a ``password`` is accepted and
        ignored by the trust authentication: for tests of masking)."""
        secret = f":{password}" if password else ""
        return f"postgresql://{SUPERUSER}{secret}@/{dbname}?host={self.socket_dir}&port={self.port}"

    def tcp_url(self, dbname: str = "postgres", **options: str) -> str:
        """A libpq URL to ``dbname`` over TCP on 127.0.0.1 (a ``tls`` cluster), with
        ``options`` as its query (``sslmode``, ``sslrootcert`` …)."""
        query = "&".join(f"{k}={v}" for k, v in options.items())
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{dbname}" + (
            f"?{query}" if query else ""
        )

    def create_database(self, name: str) -> str:
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}" TEMPLATE template0')
        return self.url(name)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with psycopg.connect(self.url(), connect_timeout=2):
                    return
            except psycopg.OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def __enter__(self) -> Cluster:
        try:
            return self.init().start()
        except BaseException:
            self.remove()
            raise

    def __exit__(self, *exc: object) -> None:
        self.remove()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _unprivileged_user() -> str:
    for name in ("postgres", "nobody"):
        with contextlib.suppress(KeyError):
            pwd.getpwnam(name)
            return name
    raise ClusterError("running as root, and there is no postgres or nobody user to run as")
