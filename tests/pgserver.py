"""A real PostgreSQL server for a test: Debian's binaries (deploy/setup-postgres.sh installs them), a
data folder of its own made by initdb, a port of its own on 127.0.0.1 (or on an address inside a
network namespace: `inside`, a command prefix such as nsenter's), run as the `postgres` user (the
server refuses root), stopped by its pid."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from conftest import ROOT, free_port


def _bin() -> Path | None:
    for d in sorted(glob.glob("/usr/lib/postgresql/*/bin")):
        if os.access(f"{d}/initdb", os.X_OK) and os.access(f"{d}/postgres", os.X_OK):
            return Path(d)
    return None


class Postgres:
    def __init__(self, inside: list[str] | tuple[str, ...] = (), host: str = "127.0.0.1"):
        if _bin() is None:
            subprocess.run(["bash", str(ROOT / "deploy" / "setup-postgres.sh")], check=True, capture_output=True)
        bindir = _bin()
        assert bindir is not None, "deploy/setup-postgres.sh left no PostgreSQL server"
        user = pwd.getpwnam("postgres")
        # Not under pytest's tmp_path: its folders are root's alone, and the server runs as postgres.
        self.folder = Path(tempfile.mkdtemp(prefix="ipe-pg-"))
        os.chown(self.folder, user.pw_uid, user.pw_gid)
        data, self.port = self.folder / "data", free_port()  # free here; a new namespace has every port free
        self.bindir, self.inside, self.host = bindir, list(inside), host
        as_pg = ["runuser", "-u", "postgres", "--"]
        subprocess.run([*as_pg, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "ipe", "--no-sync"],
                       check=True, capture_output=True)
        with open(data / "pg_hba.conf", "a") as hba:  # initdb's -A trust covers the loopback alone
            hba.write(f"host all all {host}/32 trust\n")
        self.log = open(self.folder / "server.log", "w")
        self.proc = subprocess.Popen([*self.inside, *as_pg, str(bindir / "postgres"), "-D", str(data), "-p",
                                      str(self.port), "-c", f"listen_addresses={host}",
                                      "-c", f"unix_socket_directories={self.folder}", "-c", "fsync=off"],
                                     stdout=self.log, stderr=subprocess.STDOUT)
        self.url = f"postgresql+psycopg://ipe@{host}:{self.port}/postgres"
        self._wait_ready(60.0)

    def _wait_ready(self, timeout: float) -> None:
        """Until the server takes connections, asked where its clients are (pg_isready, in `inside`)."""
        deadline = time.monotonic() + timeout
        ask = [*self.inside, str(self.bindir / "pg_isready"), "-h", self.host, "-p", str(self.port), "-U", "ipe",
               "-d", "postgres", "-t", "2"]
        while subprocess.run(ask, capture_output=True).returncode != 0:
            assert self.proc.poll() is None, (self.folder / "server.log").read_text()
            assert time.monotonic() < deadline, f"PostgreSQL not ready after {timeout:.0f} s"
            time.sleep(0.2)  # the server is starting: there is nothing to block on

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGINT)  # runuser passes it on: PostgreSQL's fast shutdown
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        subprocess.run(["pkill", "-9", "-f", f"postgres -D {self.folder}/data"], capture_output=True)
        self.log.close()
        shutil.rmtree(self.folder, ignore_errors=True)
