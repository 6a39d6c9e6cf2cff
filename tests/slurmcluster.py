"""A real Slurm cluster whose nodes are separate hosts, for the tests: munged, slurmctld and four slurmd
(n1..n4), each in a network namespace of its own with its own address, slurmctld in another, and a
"login" namespace from which the tests submit, watch and query, as a user does from a login node.

- The namespaces are joined by tests/linkemu.py, a switch in user space that gives every link 2 ms of
  latency each way and 0.1% loss for the whole run (this kernel has no netem). Each node has a second
  network (`ib0`, 10.78.0.0/24) beside the one Slurm knows it by (`eth0`, 10.77.0.0/24, its NodeAddr),
  as a cluster with an InfiniBand fabric has (the login node is on both).
- Two stand-in GPUs a node: Slurm GRES backed by character devices (`gres.conf`, AutoDetect=off), so
  Slurm hands each step its own and sets CUDA_VISIBLE_DEVICES, with no CUDA anywhere.
- A preempting partition: `batch` (the default) is preempted by `urgent` (partition_prio, REQUEUE, a
  GraceTime), as on sites with a scavenger queue.
- Slurm's default SlurmdTimeout (300 s) and KillWait (30 s), no forced oversubscription, CPU binding
  (task/affinity).
- A node is lost silently by setting its links down inside its namespace: its processes go on.

Every address lives inside the namespaces the cluster creates; every daemon is stopped by its pid. It
needs root, iproute2 and Debian's slurm-wlm and munge (deploy/setup-slurm.sh installs them)."""

from __future__ import annotations

import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DAEMONS = ("munged", "slurmctld", "slurmd", "sinfo", "sbatch", "nsenter", "ip")
NET, FABRIC = "10.77.0", "10.78.0"
# A job step's credential lives this long, and a requeued job waits as long before it starts again:
# its nodes revoked the last attempt's credential, and a batch started sooner is killed ("Job
# credential revoked"). Slurm's default is 120 s; a cluster's admin sets it in AuthInfo.
CRED_EXPIRE_S = 60
CTL_ADDR, LOGIN_ADDR = f"{NET}.1", f"{NET}.100"
GRACE_S = 60  # the batch partition's GraceTime: what a preempted job has to checkpoint


def missing() -> str | None:
    """Why no cluster can be brought up here (None if one can): installing what is missing first, as root."""
    if os.geteuid() != 0:
        return "the test cluster needs root (network namespaces, munged, slurmd)"
    if all(shutil.which(d) for d in DAEMONS):
        return None
    p = subprocess.run(["bash", str(ROOT / "deploy" / "setup-slurm.sh")], capture_output=True, text=True)
    if p.returncode != 0 or not all(shutil.which(d) for d in DAEMONS):
        return f"deploy/setup-slurm.sh could not install Slurm: {(p.stderr or p.stdout).strip()[-300:]}"
    return None


def node_addr(k: int, net: str = NET) -> str:
    return f"{net}.{10 + k}"


class Cluster:
    def __init__(self, folder: Path, nodes: int = 4, cpus: int = 2, gpus: int = 2, delay_ms: float = 2.0,
                 loss: float = 0.001):
        self.folder = folder
        self.nodes = [f"n{k}" for k in range(1, nodes + 1)]
        self.cpus, self.gpus, self.delay_ms, self.loss = cpus, gpus, delay_ms, loss
        self.conf = folder / "slurm.conf"
        self.tag = f"sc{os.getpid() % 100000}"
        self.ns = {name: f"{self.tag}{name}" for name in ("ctl", "login", *self.nodes)}
        # munged runs as the munge user, which cannot enter pytest's private folders: its own under /tmp
        self.munge = Path(tempfile.mkdtemp(prefix="ipe-munge-"))
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}
        self.links: subprocess.Popen | None = None
        self.made: list[str] = []

    # --- up and down -------------------------------------------------------------------------------
    def start(self, timeout: float = 90.0) -> None:
        f = self.folder
        f.mkdir(parents=True, exist_ok=True)
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
            self.made.append(ns)
        ports = [f"{self.ns['ctl']}:eth0:{CTL_ADDR}/24", f"{self.ns['login']}:eth0:{LOGIN_ADDR}/24",
                 f"{self.ns['login']}:ib0:{FABRIC}.100/24"]  # the login node on the fabric too, as on most sites
        for k, name in enumerate(self.nodes, start=1):
            ports += [f"{self.ns[name]}:eth0:{node_addr(k)}/24", f"{self.ns[name]}:ib0:{node_addr(k, FABRIC)}/24"]
        self.links = subprocess.Popen([sys.executable, str(ROOT / "tests" / "linkemu.py"), "--delay-ms",
                                       str(self.delay_ms), "--loss", str(self.loss), *ports],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.links.stdout.readline() if self.links.stdout else ""
        if line.strip() != "ready":
            err = self.links.stderr.read() if self.links.stderr else ""
            raise RuntimeError(f"tests/linkemu.py did not start: {err}")
        self._munged()
        self._gpus()
        host = socket.gethostname()
        n = len(self.nodes)
        self.conf.write_text("\n".join([
            f"ClusterName=ipe{os.getpid()}", f"SlurmctldHost={host}({CTL_ADDR})",
            "SlurmUser=root", "SlurmdUser=root", "AuthType=auth/munge",
            f"AuthInfo=socket={self.munge}/socket,cred_expire={CRED_EXPIRE_S}",
            "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/affinity", "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_Core", "SchedulerType=sched/backfill", "MpiDefault=none", "GresTypes=gpu",
            f"StateSaveLocation={f}/state", f"SlurmdSpoolDir={f}/spool/%n",
            f"SlurmctldPidFile={f}/slurmctld.pid", f"SlurmdPidFile={f}/slurmd-%n.pid",
            f"SlurmctldLogFile={f}/slurmctld.log", f"SlurmdLogFile={f}/slurmd-%n.log",
            "ReturnToService=2", "JobCompType=jobcomp/none", "AccountingStorageType=accounting_storage/none",
            "JobAcctGatherType=jobacct_gather/none", "InactiveLimit=0", "MinJobAge=600",
            "PreemptType=preempt/partition_prio", "PreemptMode=REQUEUE",
            *(f"NodeName={name} NodeAddr={node_addr(k)} CPUs={self.cpus} Gres=gpu:{self.gpus} State=UNKNOWN"
              for k, name in enumerate(self.nodes, start=1)),
            f"PartitionName=batch Nodes=n[1-{n}] Default=YES MaxTime=INFINITE State=UP PriorityTier=1 "
            f"PreemptMode=REQUEUE GraceTime={GRACE_S}",
            f"PartitionName=urgent Nodes=n[1-{n}] MaxTime=INFINITE State=UP PriorityTier=10 PreemptMode=OFF", ""]))
        (f / "gres.conf").write_text(
            f"AutoDetect=off\nNodeName=n[1-{n}] Name=gpu File={f}/dev/fakegpu[0-{self.gpus - 1}]\n")
        for sub in ("state", *(f"spool/{name}" for name in self.nodes)):
            (f / sub).mkdir(parents=True, exist_ok=True)
        self._daemon("ctl", ["slurmctld", "-f", str(self.conf)], f / "slurmctld.pid")
        for name in self.nodes:
            self.start_node(name)
        self.wait(lambda: set(self.idle()) == set(self.nodes), timeout, "every node idle")

    def _gpus(self) -> None:
        """Stand-in GPUs: Slurm wants character devices; /dev/null's numbers will do (nothing opens them)."""
        d = self.folder / "dev"
        d.mkdir(parents=True, exist_ok=True)
        for k in range(self.gpus):
            path = d / f"fakegpu{k}"
            if not path.exists():
                os.mknod(path, 0o666 | 0o020000, os.makedev(1, 3))

    def _munged(self) -> None:
        m = self.munge
        user = pwd.getpwnam("munge")
        key = m / "munge.key"
        key.write_bytes(os.urandom(1024))
        for p in (m, key):
            os.chown(p, user.pw_uid, user.pw_gid)
        key.chmod(0o400)
        m.chmod(0o700)
        self._daemon(None, ["runuser", "-u", "munge", "--", "munged", "--force", f"--key-file={key}",
                            f"--socket={m}/socket", f"--pid-file={m}/munged.pid", f"--log-file={m}/munged.log",
                            f"--seed-file={m}/munged.seed"], m / "munged.pid")

    def inside(self, where: str, cmd: list[str]) -> list[str]:
        """`cmd` run in the network namespace of `where` (ctl, login or a node). nsenter, not `ip netns exec`,
        which remounts /sys and leaves slurmd without its cgroup file system."""
        return [shutil.which("nsenter") or "nsenter", f"--net=/run/netns/{self.ns[where]}", *cmd]

    def _daemon(self, where: str | None, cmd: list[str], pidfile: Path, timeout: float = 30.0) -> int:
        full = self.inside(where, cmd) if where else cmd
        p = subprocess.run(full, env=self.env, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()}")
        self.wait(lambda: pidfile.is_file() and pidfile.read_text().strip().isdigit(), timeout, f"{pidfile.name}")
        return int(pidfile.read_text())

    def stop_ctld(self) -> None:
        """slurmctld stops answering, as in an admin's restart or an upgrade: SIGTERM, so that it saves
        its state first (its jobs' steps go on under their slurmd). A SIGKILL seconds after a job began
        can lose the start: the restarted slurmctld then launches the job a second time on nodes that
        still run it (launch_failed_requeued_held), a fault of Slurm's own and not the one tested here."""
        pid = int((self.folder / "slurmctld.pid").read_text())
        _signal(pid, signal.SIGTERM)
        self.wait(lambda: not _alive(pid), 60, "slurmctld to save its state and exit")
        (self.folder / "slurmctld.pid").unlink(missing_ok=True)

    def start_ctld(self) -> None:
        """slurmctld again, from its StateSaveLocation: the jobs it had are still there."""
        self._daemon("ctl", ["slurmctld", "-f", str(self.conf)], self.folder / "slurmctld.pid")
        self.wait(lambda: self.run("squeue", "-h", check=False).returncode == 0, 60, "slurmctld answering")

    def start_node(self, node: str) -> int:
        return self._daemon(node, ["slurmd", "-f", str(self.conf), "-N", node], self.folder / f"slurmd-{node}.pid")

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
        10 s), then whatever of their jobs is left (by their environment), the links and the namespaces."""
        if (self.folder / "slurmctld.pid").exists():
            self.run("scancel", "--full", "--user=root", check=False)
            try:
                self.wait(lambda: not self.run("squeue", "-h", "-t", "R,CG", check=False).stdout.strip(), 30,
                          "the jobs to end")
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
        if self.links is not None:
            self.links.terminate()
            try:
                self.links.wait(10)
            except subprocess.TimeoutExpired:
                self.links.kill()
        for ns in self.made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        shutil.rmtree(self.munge, ignore_errors=True)

    def _leftovers(self) -> list[int]:
        """Processes of this cluster: its jobs' tasks and step daemons, and anything a test started in its
        namespaces (by their environment, which names this cluster's slurm.conf)."""
        found = []
        mark = f"SLURM_CONF={self.conf}".encode()
        for d in Path("/proc").iterdir():
            if not d.name.isdigit() or int(d.name) == os.getpid():
                continue
            try:
                env = (d / "environ").read_bytes().split(b"\0")
            except OSError:
                continue
            if mark in env:
                found.append(int(d.name))
        return found

    # --- what the tests do --------------------------------------------------------------------------
    def run(self, *cmd: str, check: bool = True, where: str = "login", **kw) -> subprocess.CompletedProcess:
        """A command on the login node (or `where`), with this cluster's slurm.conf."""
        return subprocess.run(self.inside(where, list(cmd)), env=kw.pop("env", self.env), capture_output=True,
                              text=True, check=check, **kw)

    def popen(self, *cmd: str, where: str = "login", **kw) -> subprocess.Popen:
        return subprocess.Popen(self.inside(where, list(cmd)), env=kw.pop("env", self.env), **kw)

    def idle(self) -> list[str]:
        out = self.run("sinfo", "-h", "-N", "-o", "%N %t").stdout
        return [line.split()[0] for line in out.splitlines() if line.split()[1] == "idle"]

    def completing(self) -> list[str]:
        """Nodes still cleaning up after a job (sinfo's state "comp")."""
        out = self.run("sinfo", "-h", "-N", "-o", "%N %t").stdout
        return sorted({line.split()[0] for line in out.splitlines() if line.split()[1].startswith("comp")})

    def in_service(self, timeout: float = 240.0) -> None:
        """Until every node is idle, as a test expects to find the cluster. A node back from being lost
        can come back drained, "Kill task failed": its slurmstepd was still retrying, over the links that
        were down, to report its step's end when the job's kill came, and Slurm drains a node whose step
        outlives UnkillableStepTimeout. A site's admin resumes such a node; so does this, and only such a
        node: any other drain is left and times out here with sinfo's reasons."""
        deadline = time.monotonic() + timeout
        while True:
            rows = [line.split(None, 2) for line in
                    self.run("sinfo", "-h", "-N", "-o", "%N %t %E").stdout.splitlines() if line.strip()]
            if {r[0] for r in rows} == set(self.nodes) and all(r[1] == "idle" for r in rows):  # a row a partition
                return
            killed = {r[0] for r in rows if r[1] == "drain" and r[2:] and r[2].startswith("Kill task failed")}
            for name in sorted(killed):
                self.run("scontrol", "update", f"NodeName={name}", "State=RESUME", check=False)
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for every node idle: "
                                     + "; ".join(" ".join(r) for r in rows))
            time.sleep(1.0)  # polling slurmctld's view of its nodes: there is nothing to block on

    def job_state(self, job: str) -> str | None:
        """squeue's state of `job` (PENDING, RUNNING, ...), or None once it left the queue."""
        out = self.run("squeue", "-h", "-j", job, "-o", "%T", check=False).stdout.strip()
        return out or None

    def job_field(self, job: str, key: str) -> str | None:
        out = self.run("scontrol", "show", "job", job, "-o", check=False).stdout
        for part in out.split():
            if part.startswith(key + "="):
                return part.split("=", 1)[1]
        return None

    def lose_node(self, node: str) -> None:
        """Node `node` is lost silently: its links go down; its slurmd and its processes go on, unheard."""
        for dev in ("eth0", "ib0"):
            subprocess.run(["ip", "-n", self.ns[node], "link", "set", dev, "down"], check=True, capture_output=True)

    def restore_node(self, node: str) -> None:
        for dev in ("eth0", "ib0"):
            subprocess.run(["ip", "-n", self.ns[node], "link", "set", dev, "up"], check=True, capture_output=True)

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
