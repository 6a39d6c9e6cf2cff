"""A real Slurm cluster on this machine, for the tests: munged, slurmctld and three slurmd (n1, n2, n3,
each its own port, all on this host and reached at 127.0.0.1), in a folder of their own, with their own
munge socket and key, so that two clusters (two pytest workers) never meet. Debian's slurm-wlm and
munge (deploy/setup-slurm.sh installs them). Every daemon is stopped by its pid."""

from __future__ import annotations

import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DAEMONS = ("munged", "slurmctld", "slurmd", "sinfo", "sbatch")


def missing() -> str | None:
    """Why no cluster can be brought up here (None if one can): installing what is missing first, as root."""
    if all(shutil.which(d) for d in DAEMONS):
        return None
    if os.geteuid() != 0:
        return "Slurm is not installed and installing it (deploy/setup-slurm.sh) needs root"
    p = subprocess.run(["bash", str(ROOT / "deploy" / "setup-slurm.sh")], capture_output=True, text=True)
    if p.returncode != 0 or not all(shutil.which(d) for d in DAEMONS):
        return f"deploy/setup-slurm.sh could not install Slurm: {(p.stderr or p.stdout).strip()[-300:]}"
    return None


def _free_ports(n: int) -> int:
    """The first of n consecutive ports that are free now (slurm.conf takes a node range as a range)."""
    for _ in range(200):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n > 65535:
            continue
        try:
            held = []
            for k in range(n):
                t = socket.socket()
                held.append(t)
                t.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for t in held:
                t.close()
    raise RuntimeError("no run of free ports")


class Cluster:
    def __init__(self, folder: Path, nodes: int = 3, cpus: int = 2):
        self.folder = folder
        self.nodes = [f"n{k}" for k in range(1, nodes + 1)]
        self.cpus = cpus
        self.conf = folder / "slurm.conf"
        # munged runs as the munge user, which cannot enter pytest's private folders: its own under /tmp
        self.munge = Path(tempfile.mkdtemp(prefix="ipe-munge-"))
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}

    # --- up and down -------------------------------------------------------------------------------
    def start(self, timeout: float = 60.0) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        self._munged()
        ctl, base = _free_ports(1), _free_ports(len(self.nodes))
        host = socket.gethostname()
        f = self.folder
        self.conf.write_text("\n".join([
            f"ClusterName=ipe{os.getpid()}", f"SlurmctldHost={host}", f"SlurmctldPort={ctl}",
            "SlurmUser=root", "SlurmdUser=root", "AuthType=auth/munge", f"AuthInfo=socket={self.munge}/socket",
            "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none", "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_Core", "SchedulerType=sched/backfill", "MpiDefault=none",
            f"StateSaveLocation={f}/state", f"SlurmdSpoolDir={f}/spool/%n",
            f"SlurmctldPidFile={f}/slurmctld.pid", f"SlurmdPidFile={f}/slurmd-%n.pid",
            f"SlurmctldLogFile={f}/slurmctld.log", f"SlurmdLogFile={f}/slurmd-%n.log",
            "ReturnToService=2", "JobCompType=jobcomp/none", "AccountingStorageType=accounting_storage/none",
            "JobAcctGatherType=jobacct_gather/none", "SlurmctldTimeout=30", "SlurmdTimeout=30",
            "InactiveLimit=0", "MinJobAge=600", "KillWait=20",
            f"NodeName=n[1-{len(self.nodes)}] NodeHostname={host} NodeAddr=127.0.0.1 "
            f"Port={base}-{base + len(self.nodes) - 1} CPUs={self.cpus} State=UNKNOWN",
            f"PartitionName=debug Nodes=n[1-{len(self.nodes)}] Default=YES MaxTime=INFINITE State=UP "
            "OverSubscribe=FORCE", ""]))
        for sub in ("state", *(f"spool/{n}" for n in self.nodes)):
            (f / sub).mkdir(parents=True, exist_ok=True)
        self._daemon(["slurmctld", "-f", str(self.conf)], f / "slurmctld.pid")
        for n in self.nodes:
            self.start_node(n)
        self.wait(lambda: set(self.idle()) == set(self.nodes), timeout, "every node idle")

    def _munged(self) -> None:
        m = self.munge
        user = pwd.getpwnam("munge")
        key = m / "munge.key"
        key.write_bytes(os.urandom(1024))
        for p in (m, key):
            os.chown(p, user.pw_uid, user.pw_gid)
        key.chmod(0o400)
        m.chmod(0o700)
        self._daemon(["runuser", "-u", "munge", "--", "munged", "--force", f"--key-file={key}",
                      f"--socket={m}/socket", f"--pid-file={m}/munged.pid", f"--log-file={m}/munged.log",
                      f"--seed-file={m}/munged.seed"], m / "munged.pid")

    def _daemon(self, cmd: list[str], pidfile: Path, timeout: float = 30.0) -> int:
        p = subprocess.run(cmd, env=self.env, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()}")
        self.wait(lambda: pidfile.is_file() and pidfile.read_text().strip().isdigit(), timeout, f"{pidfile.name}")
        return int(pidfile.read_text())

    def start_node(self, node: str) -> int:
        return self._daemon(["slurmd", "-f", str(self.conf), "-N", node], self.folder / f"slurmd-{node}.pid")

    def pids(self) -> list[int]:
        out = []
        for pidfile in [self.munge / "munged.pid", self.folder / "slurmctld.pid",
                        *(self.folder / f"slurmd-{n}.pid" for n in self.nodes)]:
            try:
                out.append(int(pidfile.read_text()))
            except (OSError, ValueError):
                continue
        return out

    def stop(self) -> None:
        """Every job cancelled (up to 30 s for them to end), every daemon stopped by its pid (KILL after
        10 s), then whatever of their jobs is left: step daemons and tasks, with SIGKILL."""
        subprocess.run(["scancel", "--full", "--user=root"], env=self.env, capture_output=True)
        try:
            self.wait(lambda: not self.run("squeue", "-h", check=False).stdout.strip(), 30, "the jobs to end")
        except AssertionError:
            pass  # killed below
        for pid in self.pids():
            _signal(pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for pid in self.pids():
            while _alive(pid) and time.monotonic() < deadline:
                time.sleep(0.1)  # a daemon's own exit: nothing to block on
            _signal(pid, signal.SIGKILL)
        for pid in self._leftovers():
            _signal(pid, signal.SIGKILL)
        shutil.rmtree(self.munge, ignore_errors=True)

    def _leftovers(self, node: str | None = None) -> list[int]:
        """Processes of this cluster's jobs (on `node`, or on any): tasks (by their environment) and the
        step daemons that serve them (by the spool folder they keep open)."""
        found = []
        for d in Path("/proc").iterdir():
            if not d.name.isdigit() or int(d.name) == os.getpid():
                continue
            try:
                env = (d / "environ").read_bytes().split(b"\0")
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            ours = f"SLURM_CONF={self.conf}".encode() in env and b"SLURM_JOB_ID=" in b"".join(env)
            if ours and (node is None or f"SLURMD_NODENAME={node}".encode() in env):
                found.append(int(d.name))
            elif cmd.startswith(b"slurmstepd") and (served := self._stepd_of(int(d.name))) is not None:
                if node is None or served == node:
                    found.append(int(d.name))
        return found

    # --- what the tests do --------------------------------------------------------------------------
    def run(self, *cmd: str, check: bool = True, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(list(cmd), env=self.env, capture_output=True, text=True, check=check, **kw)

    def idle(self) -> list[str]:
        out = self.run("sinfo", "-h", "-N", "-o", "%N %t").stdout
        return [line.split()[0] for line in out.splitlines() if line.split()[1] == "idle"]

    def job_state(self, job: str) -> str | None:
        """squeue's state of `job` (PENDING, RUNNING, ...), or None once it left the queue."""
        out = self.run("squeue", "-h", "-j", job, "-o", "%T", check=False).stdout.strip()
        return out or None

    def kill_node(self, node: str) -> list[int]:
        """Node `node` is lost: its slurmd and every process of its job steps, with SIGKILL. The pids."""
        victims = [int(self.folder.joinpath(f"slurmd-{node}.pid").read_text()), *self._leftovers(node)]
        for pid in victims:
            _signal(pid, signal.SIGKILL)
        return victims

    def _stepd_of(self, pid: int) -> str | None:
        """The node a slurmstepd serves, from the spool folder it keeps open."""
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                m = re.match(re.escape(str(self.folder / "spool")) + r"/(n\d+)/", target)
                if m:
                    return m.group(1)
        except OSError:
            return None
        return None

    @staticmethod
    def wait(pred, timeout: float, what: str, every: float = 0.2) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
            time.sleep(every)  # polling the daemons' state: there is nothing to block on


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass
