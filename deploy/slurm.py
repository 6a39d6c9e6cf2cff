"""One run over the nodes of a Slurm allocation (`ipe-slurm`, `deploy/slurm.sh`).

From a login node, `ipe-slurm [SLURM FLAGS] [RUN FLAGS]` checks the run's flags and that the nodes
asked for hold its learners, writes the job's batch script into the run folder and submits it with
sbatch. Inside an allocation (salloc, or a batch script of one's own: SLURM_JOB_ID is set) it runs the
run in that allocation instead. Either way the job's payload is `python -m deploy.slurm --in-job`:

- the allocation's first node runs the replay server (the run's Zenoh router) and the chief; the
  learners are spread over the nodes, `--learners-per-node` each (`--head-learners` of them on the first
  node), each learner its own srun step with its own cores (`--exact -c C`) and GPUs (`--gpus-per-task`);
- the endpoint is the first node's address (its NodeAddr, or `--interface`'s address there), with a port
  found free on that node; it goes into the run folder's config.json, where ipe-watch and ipe-play find it;
- a step that dies is started again from its checkpoint, with local.sh's restart limits; a learner node
  that stops answering is lost: its learners start again on a node of the job with room, or the run goes
  on without them; the first node lost, a guard step on the second requeues the job;
- before the time limit (--signal-before) and when preempted, every process is signalled through Slurm
  itself (never through its srun client, which would SIGKILL it) and checkpoints; the job then requeues
  itself, at most --max-requeues times, and a requeued job goes on from the checkpoints (--resume).

One srun step per process (not one `srun --multi-prog`): a step that dies can be started again on its
own, and each process keeps its own log file and exit code.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from deploy import launch  # noqa: E402
from proto import RunConfig  # noqa: E402
from proto.events import Events, configure  # noqa: E402
from proto.runinfo import RUN_MARKER, commit_of, degraded_fields, log_audit  # noqa: E402
from proto.runtime import EXIT_BAD_INPUT, EXIT_INTERRUPTED, fail, parse  # noqa: E402

PROG = "ipe-slurm"
PROBE_EVERY_S = 5.0


def _say(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Layout:
    """Where a run's learners go in an allocation of `nodes` nodes, and what each node asks for."""

    nodes: int
    per_node: int  # learners on each node after the first
    head: int = 0  # learners on the first node, beside the replay server and the chief
    cpus: int = 2  # cores a learner step gets (the learner and its env process)
    gpus: int = 0  # GPUs a learner step gets

    @property
    def capacity(self) -> int:
        return self.head + (self.nodes - 1) * self.per_node

    @property
    def slots(self) -> int:
        """Learner steps every node has cores (and GPUs) for: Slurm asks each node of a job for the same."""
        return max(self.per_node, self.head)

    @property
    def cpus_per_node(self) -> int:
        return max(self.slots * self.cpus, 1)

    def room(self, node: int) -> int:
        """Learner steps node `node` of the allocation may hold (the first: only if it was given learners)."""
        return self.slots if node > 0 or self.head > 0 else 0

    def node_of(self, learner: int) -> int:
        """The index in the allocation's node list of learner i's node: the first `head` on node 0, then
        `per_node` a node in order."""
        if learner < self.head:
            return 0
        return 1 + (learner - self.head) // self.per_node

    def check(self, learners: int) -> None:
        if learners > self.capacity:
            where = f"{self.per_node} per node on the {self.nodes - 1} nodes after the first"
            if self.head:
                where += f" and {self.head} on the first"
            fail(f"--learners {learners} do not fit the allocation: {self.nodes} nodes hold {self.capacity} "
                 f"learners ({where}); ask for more --nodes or --learners-per-node", EXIT_BAD_INPUT)


def slurm_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, add_help=False, allow_abbrev=False)  # --learners is the run's
    ap.add_argument("--partition")
    ap.add_argument("--time", help="the job's time limit, as sbatch takes it (e.g. 12:00:00)")
    ap.add_argument("--account")
    ap.add_argument("--nodes", type=int)
    ap.add_argument("--learners-per-node", type=int)
    ap.add_argument("--head-learners", type=int)
    ap.add_argument("--cpus-per-learner", type=int, default=2)
    ap.add_argument("--gpus-per-learner", type=int, default=0)
    ap.add_argument("--exclusive", action="store_true")
    ap.add_argument("--signal-before", type=int, default=120)
    ap.add_argument("--max-requeues", type=int, default=10)
    ap.add_argument("--node-timeout", type=float)
    ap.add_argument("--interface")
    ap.add_argument("--endpoint-host")
    ap.add_argument("--secure")
    ap.add_argument("--job-name")
    ap.add_argument("--sbatch", action="append", default=[])
    ap.add_argument("--in-job", action="store_true")
    return ap


SLURM_HELP = """Slurm flags (the others are the run's, as deploy/local.sh takes them):
  --nodes N               nodes of the job (default: what the learners need)
  --learners-per-node L   learners on each node after the first (default: as many as a node of the
                          partition has cores for, --cpus-per-learner each, and GPUs for)
  --head-learners K       learners on the first node, beside the replay server and the chief (default 0;
                          with --gpus-per-learner, L: every node of a job gets the same GPUs)
  --cpus-per-learner C    cores of each learner step, bound to it (srun --exact -c C; default 2: the
                          learner and its env process)
  --gpus-per-learner G    GPUs of each learner step, its own (srun --gpus-per-task G); passes --device cuda,
                          which each learner checks on its node
  --exclusive             whole nodes for the job (default: the cores and GPUs its learners need)
  --signal-before S       checkpoint S s before the time limit and requeue (default 120)
  --max-requeues R        requeue at a time limit or a preemption at most R times (default 10); then the
                          run stops with its checkpoints, said in slurm/exit.json
  --node-timeout S        a learner's node that does not answer for S s is lost (default --peer-timeout
                          + 30); the first node lost, the job requeues itself
  --interface NAME        the first node's address on this interface (e.g. ib0) is the run's endpoint
                          (default: its NodeAddr); or --endpoint-host HOST
  --partition P, --time T, --account A, --job-name NAME   as sbatch takes them
  --secure DIR            deploy/secure.py's output: TLS, a password per process, access control
  --sbatch ARG            one more sbatch argument, passed as it is (repeat it)
Inside an allocation (salloc, or a batch script of one's own) the run runs there, in its nodes."""


def split(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """The Slurm flags and the run's flags."""
    ns, rest = slurm_parser().parse_known_args(argv)
    bad = [f"--{k.replace('_', '-')} must be >= {low}, got {v}" for k, low in
           (("learners_per_node", 1), ("head_learners", 0), ("cpus_per_learner", 1), ("gpus_per_learner", 0),
            ("signal_before", 0), ("max_requeues", 0), ("nodes", 1), ("node_timeout", 1))
           if (v := getattr(ns, k)) is not None and v < low]
    if bad:
        fail("; ".join(bad), EXIT_BAD_INPUT)
    if ns.interface and ns.endpoint_host:
        fail("--interface and --endpoint-host both name the endpoint's address: give one", EXIT_BAD_INPUT)
    return ns, rest


def node_size(partition: str | None) -> tuple[int, int] | None:
    """(cores, GPUs) of the smallest node of `partition` (the default one if None), from sinfo."""
    p = subprocess.run(["sinfo", "-h", "-N", "-o", "%P %c %G"], capture_output=True, text=True)
    if p.returncode != 0:
        return None
    sizes = []
    for line in p.stdout.splitlines():
        parts = line.split()
        if len(parts) != 3:
            continue
        part, cpus, gres = parts
        if (partition is None and part.endswith("*")) or part.rstrip("*") == partition:
            gpus = sum(int(m.group(1)) for m in re.finditer(r"gpu(?::[^:,(]+)?:(\d+)", gres))
            sizes.append((int(cpus), gpus))
    return (min(c for c, _ in sizes), min(g for _, g in sizes)) if sizes else None


def layout_for(ns: argparse.Namespace, learners: int, say=_say) -> Layout:
    """The job's layout from the flags, its defaults from the partition's nodes."""
    c, g = ns.cpus_per_learner, ns.gpus_per_learner
    per = ns.learners_per_node
    if per is None:
        size = node_size(ns.partition)
        if size is None:
            per = 1
            say("the partition's node size is not known (sinfo): 1 learner a node (--learners-per-node)")
        else:
            cpus, gpus = size
            per = max(1, min(cpus // c, gpus // g if g else cpus))
    per = min(per, max(learners, 1))
    head = ns.head_learners if ns.head_learners is not None else (per if g else 0)
    if g and head != per:
        fail(f"with --gpus-per-learner every node of the job gets the same GPUs, the first one too: "
             f"--head-learners {head} would leave {(per - head) * g} GPUs of it idle (give --head-learners {per}, "
             f"or leave it out)", EXIT_BAD_INPUT)
    nodes = ns.nodes or 1 + -(-max(learners - head, 0) // per)
    return Layout(nodes, per, head, c, g)


def run_flags(ns: argparse.Namespace, rest: list[str]) -> list[str]:
    """The flags every process of the run gets, from the run's flags and the Slurm ones that set some."""
    out = list(rest)
    if ns.secure:
        out += ["--zenoh-config", str(Path(ns.secure).resolve())]
    if ns.gpus_per_learner and not launch._on_command_line(rest, "--device"):
        out += ["--device", "cuda"]
    return out


def resolved(rest: list[str]) -> RunConfig:
    """The run's configuration with a name and an absolute run folder (the job may run elsewhere)."""
    cfg = parse(RunConfig, launch.DESCRIPTION, rest, prog=PROG)
    if not launch._given(rest, cfg, "run"):
        cfg.run = f"{cfg.default_run_name()}__{time.strftime('%Y%m%d-%H%M%S')}"
    cfg.run_dir = str(Path(cfg.run_dir).resolve())
    return cfg


def _without(flags: list[str], *names: str) -> list[str]:
    """`flags` without the one-value flags `names` (given again, resolved, after them)."""
    out, skip = [], False
    for a in flags:
        if skip:
            skip = False
        elif a in names:
            skip = True
        elif not any(a.startswith(n + "=") for n in names):
            out.append(a)
    return out


def job_flags(ns: argparse.Namespace, layout: Layout) -> list[str]:
    """The Slurm flags the payload needs again inside the job (the layout as it was resolved)."""
    out = [f"--learners-per-node={layout.per_node}", f"--head-learners={layout.head}",
           f"--signal-before={ns.signal_before}", f"--cpus-per-learner={layout.cpus}",
           f"--gpus-per-learner={layout.gpus}",
           f"--max-requeues={ns.max_requeues}"]
    for key in ("node_timeout", "interface", "endpoint_host"):
        if getattr(ns, key) is not None:
            out.append(f"--{key.replace('_', '-')}={getattr(ns, key)}")
    return out


def batch_script(cfg: RunConfig, ns: argparse.Namespace, layout: Layout, flags: list[str],
                 python: str = sys.executable) -> str:
    """The job's batch script: sbatch's options, then the payload (`python -m deploy.slurm --in-job`)."""
    folder = cfg.run_path() / "slurm"
    opts = [f"--job-name={ns.job_name or 'ipe-' + cfg.run}", f"--nodes={layout.nodes}",
            "--ntasks-per-node=1", f"--cpus-per-task={layout.cpus_per_node}",
            *(["--exclusive"] if ns.exclusive else []),
            f"--output={folder}/job-%j.out", "--open-mode=append",
            "--requeue",  # a preempted job comes back (and this one requeues itself at its time limit)
            "--no-kill",  # a lost node is a lapse of its learners, not the end of the run
            f"--signal=B:USR1@{ns.signal_before}"]  # the batch shell only: it signals the tasks through Slurm
    for key in ("partition", "time", "account"):
        if getattr(ns, key):
            opts.append(f"--{key}={getattr(ns, key)}")
    if layout.gpus:
        opts.append(f"--gres=gpu:{layout.slots * layout.gpus}")
    payload = [python, "-m", "deploy.slurm", "--in-job", *job_flags(ns, layout),
               *_without(flags, "--run", "--run-dir"), "--run", cfg.run, "--run-dir", cfg.run_dir]
    lines = ["#!/bin/bash", f"# {PROG}: run {cfg.run}, written {time.strftime('%Y-%m-%d %H:%M:%S')}"]
    lines += [f"#SBATCH {o}" for o in opts]
    lines += [f"#SBATCH {a}" for a in ns.sbatch]
    lines += [f"cd {shlex.quote(str(ROOT))}", "exec " + shlex.join(payload)]
    return "\n".join(lines) + "\n"


def sbatch(script: Path, extra: tuple[str, ...] | list[str] = ()) -> str:
    """Submit `script`; its job id. sbatch's own message and exit 1 if it refuses."""
    p = subprocess.run(["sbatch", "--parsable", *extra, str(script)], capture_output=True, text=True)
    if p.returncode != 0:
        fail(f"sbatch refused the job: {(p.stderr or p.stdout).strip()}", 1)
    return p.stdout.strip().split(";")[0]


def need_slurm(command: str) -> None:
    if shutil.which(command) is None:
        fail(f"no Slurm here: {command} is not on the PATH (for machines without Slurm, start learners by "
             "hand: README \"Running across machines\", --local-learners)", EXIT_BAD_INPUT)


def submit(argv: list[str], extra_sbatch: tuple[str, ...] | list[str] = (), say=_say) -> tuple[str, RunConfig]:
    """Check, write the batch script, sbatch it: (job id, the run's config)."""
    ns, rest = split(argv)
    need_slurm("sbatch")
    flags = run_flags(ns, rest)
    cfg = resolved(flags)
    from learner.checks import refuse_bad_input

    refuse_bad_input(cfg, device=False)  # the device is each learner's node's: checked there
    if (cfg.run_path() / "config.json").exists() and not cfg.resume:
        fail(f"{cfg.run_path()} holds run {cfg.run} already: --resume to go on with it, or another --run",
             EXIT_BAD_INPUT)
    layout = layout_for(ns, cfg.learners, say)
    layout.check(cfg.learners)
    folder = cfg.run_path() / "slurm"
    folder.mkdir(parents=True, exist_ok=True)
    script = folder / "job.sh"
    script.write_text(batch_script(cfg, ns, layout, flags))
    job = sbatch(script, list(extra_sbatch))
    (folder / "job.json").write_text(json.dumps({"job": job, "submitted": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                                 "script": str(script)}, indent=2) + "\n")
    say(f"run {cfg.run}: job {job} submitted ({layout.nodes} nodes, {layout.slots} learner steps a node of "
        f"{layout.cpus} cores{f' and {layout.gpus} GPUs' if layout.gpus else ''}); files in {cfg.run_path()}/, "
        f"the job's own output in {folder}/job-{job}.out")
    return job, cfg


# --- inside the job -----------------------------------------------------------------------------

def scontrol(*args: str) -> str:
    return subprocess.run(["scontrol", *args], capture_output=True, text=True, check=True).stdout


def hostnames(nodelist: str) -> list[str]:
    return scontrol("show", "hostnames", nodelist).split()


def node_addr(node: str) -> str:
    """The address Slurm reaches `node` at (NodeAddr; NodeHostname and the name are its defaults)."""
    m = re.search(r"\bNodeAddr=(\S+)", scontrol("show", "node", node, "-o"))
    return m.group(1) if m else node


def slurmd_port() -> int:
    m = re.search(r"^SlurmdPort\s*=\s*(\d+)", scontrol("show", "config"), re.M)
    return int(m.group(1)) if m else 6818


def job_field(job: str, key: str) -> str | None:
    """A field of `scontrol show job` (None when slurmctld does not answer or the field is absent)."""
    try:
        out = scontrol("show", "job", job, "-o")
    except (subprocess.CalledProcessError, OSError):
        return None
    m = re.search(rf"\b{key}=(\S+)", out)
    return m.group(1) if m else None


def interface_addr(name: str) -> str:
    """The IPv4 address of network interface `name` on this node (SIOCGIFADDR)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name[:15].encode()))
    return socket.inet_ntoa(packed[20:24])


def free_port() -> int:
    """A port free on this node now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def where_here(interface: str | None) -> str:
    """`--where`: "ADDR PORT" of this node (ADDR "-" for its NodeAddr), run as a step on the first node."""
    addr = "-"
    if interface:
        try:
            addr = interface_addr(interface)
        except OSError as exc:
            fail(f"--interface {interface}: no IPv4 address on node {os.environ.get('SLURMD_NODENAME', '?')} "
                 f"({exc.strerror})", EXIT_BAD_INPUT)
    return f"{addr} {free_port()}"


def first_node_endpoint(ns: argparse.Namespace, first: str) -> tuple[str, int]:
    """The address the others reach the first node at and a port free there: found on that node itself,
    where the router binds (under salloc this process runs elsewhere: then through a step there)."""
    if os.environ.get("SLURMD_NODENAME") == first:
        addr, port = where_here(ns.interface).split()
    else:
        cmd = ["srun", "--overlap", "--nodes=1", "--ntasks=1", f"--nodelist={first}", "--quiet", sys.executable,
               "-m", "deploy.slurm", "--where", *([f"--interface={ns.interface}"] if ns.interface else [])]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if p.returncode != 0 or len(p.stdout.split()) != 2:
            fail(f"finding the first node's address and a free port there failed: {(p.stderr or p.stdout).strip()}",
                 p.returncode or 1)
        addr, port = p.stdout.split()
    if ns.endpoint_host:
        addr = ns.endpoint_host
    elif addr == "-":
        addr = node_addr(first)
    return addr, int(port)


def reachable(addr: str, port: int, timeout: float = 3.0) -> bool:
    try:
        with socket.create_connection((addr, port), timeout=timeout):
            return True
    except OSError:
        return False


class Record:
    """slurm/exit.json and complete.json of this attempt of the job, unless a guard fenced it: an attempt
    whose first node was lost may still run there, cut off, and must not overwrite what the guard said or
    what the requeued attempt writes."""

    def __init__(self, cfg: RunConfig, job: str, restart: int):
        self.cfg, self.job, self.restart = cfg, job, restart
        self.folder = cfg.run_path() / "slurm"

    def fenced(self) -> bool:
        try:
            f = json.loads((self.folder / "fence.json").read_text())
        except (OSError, ValueError):
            return False
        return str(f.get("job")) == self.job and int(f.get("restart", -1)) == self.restart

    def write(self, record: dict, complete: bool = False) -> None:
        if self.fenced():
            _say(f"this attempt was fenced by its guard (slurm/fence.json): not writing exit.json ({record['state']})")
            return
        tmp = self.folder / "exit.json.tmp"
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        os.replace(tmp, self.folder / "exit.json")
        if complete:
            (self.cfg.run_path() / RUN_MARKER).write_text(json.dumps(record, indent=2) + "\n")


class SlurmRun(launch.Run):
    """launch.Run whose processes are srun steps, each on its node of the allocation."""

    def __init__(self, cfg: RunConfig, argv: list[str], nodes: list[str], layout: Layout, job: str,
                 node_timeout: float, events: Events):
        super().__init__(cfg, argv)
        self.nodes, self.layout, self.job, self.events = nodes, layout, job, events
        self.node_timeout = node_timeout
        self.placed = {i: nodes[layout.node_of(i)] for i in range(cfg.learners)}
        self.lost: set[str] = set()
        self.heard = {n: time.monotonic() for n in nodes}
        self._probe_stop = threading.Event()
        self._port = slurmd_port()
        self._addrs = {n: node_addr(n) for n in nodes[1:]}
        threading.Thread(target=self._probe, daemon=True, name="node-probe").start()

    def other_endpoint(self) -> str:
        return f"{self.cfg.endpoint.rpartition(':')[0]}:{free_port()}"

    def node(self, role: launch.Role) -> str:
        return self.placed[int(role.extra[-1])] if role.module == "learner" else self.nodes[0]

    def command(self, role: launch.Role, args: list[str]) -> list[str]:
        step = ["srun", "--nodes=1", "--ntasks=1", f"--nodelist={self.node(role)}", f"--job-name={role.name}",
                "--kill-on-bad-exit=0", "--quiet"]
        if role.module == "learner":  # its own cores and GPUs: steps without --overlap get disjoint ones
            step += ["--exact", f"--cpus-per-task={self.layout.cpus}"]
            if self.layout.gpus:
                step.append(f"--gpus-per-task={self.layout.gpus}")
        else:  # the replay server and the chief share the first node's cores with whatever runs there
            step += ["--overlap", *(["--gres=none"] if self.layout.gpus else [])]
        return [*step, *args]

    def stopped_from_outside(self, role: launch.Role, code: int) -> bool:
        # Under Slurm nothing but Slurm signals a step's task: one stopped by a signal means the job is
        # being stopped (preempted, cancelled, requeued), and nothing is started again.
        return code == EXIT_INTERRUPTED

    def stop(self, grace: float = 5.0, replay_grace: float = 60.0) -> None:
        """Every task of the job signalled through Slurm (`scancel --signal=TERM`: the tasks, not the batch
        shell), each writes its checkpoint and ends; an srun client that outlives `replay_grace` + `grace`
        s is killed."""
        self._probe_stop.set()
        if self.alive():
            sc = subprocess.run(["scancel", "--signal=TERM", self.job], capture_output=True, text=True)
            if sc.returncode != 0:  # slurmctld does not answer: TERM the clients, which KILL their tasks
                _say(f"scancel --signal=TERM {self.job} failed ({sc.stderr.strip()}): signalling the srun clients")
                for q in self.alive():
                    q.terminate()
        # A lost node's steps never answer: their srun clients go at once, not after the grace.
        for role in self.roles:
            if role.proc is not None and role.proc.poll() is None and self.node(role) in self.unheard():
                role.proc.kill()
        deadline = time.monotonic() + replay_grace + grace
        from proto.waiting import until

        until(lambda: not self.alive(), deadline - time.monotonic(), every=0.1)
        for role in self.roles:
            if role.proc is not None and role.proc.poll() is None:
                _say(f"{role.name} did not stop within {replay_grace + grace:.0f} s: killing its srun client")
                role.proc.kill()
        for p in self.procs:
            p.wait()

    # --- lost nodes ------------------------------------------------------------------------------
    def _probe(self) -> None:
        """Every few seconds, whether each learner node's slurmd answers (a TCP connect from this node)."""
        while not self._probe_stop.wait(PROBE_EVERY_S):
            for n, addr in self._addrs.items():
                if n not in self.lost and reachable(addr, self._port):
                    self.heard[n] = time.monotonic()

    def unheard(self, for_s: float = 3 * PROBE_EVERY_S) -> set[str]:
        """Learner nodes whose slurmd has not answered for `for_s` s (lost ones included)."""
        now = time.monotonic()
        return self.lost | {n for n in self.nodes[1:] if now - self.heard[n] > for_s}

    def tick(self) -> None:
        now = time.monotonic()
        for n in self.nodes[1:]:
            if n not in self.lost and now - self.heard[n] > self.node_timeout:
                self._lose(n)

    def _lose(self, node: str) -> None:
        self.lost.add(node)
        on_it = [r for r in self.roles if r.module == "learner" and self.node(r) == node]
        _say(f"node {node} has not answered for {self.node_timeout:.0f} s: lost, with learners "
             f"{', '.join(r.name for r in on_it) or 'none'}")
        self.events.emit("node_lost", node=node, learners=[int(r.extra[-1]) for r in on_it])
        for role in on_it:
            if role.proc is not None and role.proc.poll() is None:
                role.proc.kill()  # its srun client, here; the task, cut off, ends at its --peer-timeout
                role.proc.wait()
            role.restart_at = None
            new = self._room()
            i = int(role.extra[-1])
            if new is None:
                role.proc = None
                _say(f"{role.name}: no node of the job has room for it; the run goes on without it")
                self.events.emit("learner_left_out", learner=i, node=node)
                continue
            self.placed[i] = new
            self.start(role, resume=True)
            _say(f"{role.name} started again on {new}, from its checkpoint")
            self.events.emit("learner_moved", learner=i, source=node, node=new)

    def _room(self) -> str | None:
        """A node of the job that answers and has a learner slot free."""
        for k, n in enumerate(self.nodes):
            if n in self.lost:
                continue
            used = sum(1 for r in self.roles if r.module == "learner" and r.proc is not None and self.node(r) == n)
            if used < self.layout.room(k):
                return n
        return None


class Requeue(Exception):
    """SIGUSR1: the time limit is near; checkpoint everything and requeue the job."""


def guard(argv: list[str]) -> int:
    """`--guard`: a step on the second node watching the first (the replay server, the chief and the batch
    script). The first node unheard for --timeout s: the job requeues (or, past its cap, is cancelled),
    and the attempt on the first node is fenced off from the run folder's records."""
    ap = argparse.ArgumentParser(prog=f"{PROG} --guard")
    for flag, kind in (("--job", str), ("--restart", int), ("--node", str), ("--addr", str), ("--port", int),
                       ("--timeout", float), ("--max-requeues", int), ("--folder", Path)):
        ap.add_argument(flag, type=kind, required=True)
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    events = Events(a.folder, "slurm")
    heard = time.monotonic()
    while True:
        if reachable(a.addr, a.port):
            heard = time.monotonic()
        elif time.monotonic() - heard > a.timeout:
            break
        time.sleep(PROBE_EVERY_S)  # the probe's period: nothing to wait on
    requeue = a.restart < a.max_requeues
    reason = f"the first node {a.node} has not answered for {a.timeout:.0f} s"
    slurm = a.folder / "slurm"
    (slurm / "fence.json").write_text(json.dumps({"job": a.job, "restart": a.restart, "reason": reason}) + "\n")
    record = {"run": a.folder.name, "exit": EXIT_INTERRUPTED, "state": "requeued" if requeue else "failed",
              "reason": reason + ("" if requeue else f"; requeued {a.restart} times already (--max-requeues)"),
              "slurm_job": a.job, "restart": a.restart, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (slurm / "exit.json").write_text(json.dumps(record, indent=2) + "\n")
    events.emit("first_node_lost", node=a.node, requeue=requeue)
    _say(f"{reason}: {'requeueing' if requeue else 'cancelling'} job {a.job}")
    subprocess.run(["scontrol", "requeue", a.job] if requeue else ["scancel", a.job])
    return 0


def in_job(argv: list[str]) -> int:
    ns, rest = split(argv)
    job = os.environ.get("SLURM_JOB_ID")
    if job is None:
        fail("--in-job runs inside a Slurm job (SLURM_JOB_ID is not set)", EXIT_BAD_INPUT)
    need_slurm("srun")
    nodes = hostnames(os.environ["SLURM_JOB_NODELIST"])
    cfg = resolved(rest)
    layout = layout_for(ns, cfg.learners)
    layout = Layout(len(nodes), layout.per_node, layout.head, layout.cpus, layout.gpus)
    layout.check(cfg.learners)
    from proto import checkpoint

    restarts = int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0)
    resume = checkpoint.find(cfg.run_path() / "checkpoints" / "chief") is not None
    # A port the system hands out as free on the first node, where the router binds (jobs that share a
    # node never race for one default port); taken between the check and the bind, another one.
    addr, port = first_node_endpoint(ns, nodes[0])
    cfg.endpoint = f"{'tls' if cfg.zenoh_config else 'tcp'}/{addr}:{port}"
    cfg.resume = resume
    flags = [*_without([a for a in rest if a != "--resume"], "--run", "--run-dir", "--endpoint"), "--run", cfg.run,
             "--run-dir", cfg.run_dir, *(["--resume"] if resume else []), "--endpoint", cfg.endpoint]
    (cfg.run_path() / "slurm").mkdir(parents=True, exist_ok=True)
    cfg.write(cfg.run_path() / "config.json")
    events = configure(cfg.run_path(), "slurm")  # supervise's events too
    record = Record(cfg, job, restarts)
    node_timeout = ns.node_timeout or cfg.peer_timeout + 30.0  # a cut-off learner ends before its successor
    launch.NAME = PROG
    run = SlurmRun(cfg, flags, nodes, layout, job, node_timeout, events)
    run.chose_endpoint = True
    _say(f"job {job} (restart {restarts}) on {','.join(nodes)}: replay server and chief on {nodes[0]}, learners "
         + ", ".join(f"{i}@{n}" for i, n in run.placed.items()) + f"; endpoint {cfg.endpoint}"
         + ("; going on from the run's checkpoints" if resume else ""))
    events.emit("job_started", job=job, restart=restarts, nodes=nodes, endpoint=cfg.endpoint, resume=resume,
                placed={str(i): n for i, n in run.placed.items()})
    guard_proc = None
    if len(nodes) > 1:
        guard_proc = subprocess.Popen(
            ["srun", "--overlap", "--nodes=1", "--ntasks=1", f"--nodelist={nodes[1]}", "--job-name=guard", "--quiet",
             "--kill-on-bad-exit=0", *(["--gres=none"] if layout.gpus else []), sys.executable, "-m", "deploy.slurm",
             "--guard", "--job", job, "--restart", str(restarts), "--node", nodes[0], "--addr", node_addr(nodes[0]),
             "--port", str(slurmd_port()), "--timeout", str(node_timeout), "--max-requeues", str(ns.max_requeues),
             "--folder", str(cfg.run_path())], cwd=ROOT, stdin=subprocess.DEVNULL)
    started = time.monotonic()

    def interrupted(signum, _frame) -> None:
        raise Requeue if signum == signal.SIGUSR1 else launch.Interrupted

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
        signal.signal(s, interrupted)
    state, reason, requeue = "ended", "", False
    try:
        code = launch.supervise(run)
        reason = "the chief's exit"
    except (launch.Interrupted, Requeue) as exc:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
            signal.signal(s, signal.SIG_IGN)
        if isinstance(exc, Requeue):
            why, requeue = f"the time limit is {ns.signal_before} s away", True
            events.emit("time_limit")
        elif job_field(job, "PreemptTime") not in (None, "None"):
            why, requeue = "preempted", True
            events.emit("preempted")
        else:
            why = "stopped by a signal" + (f" ({exc})" if str(exc) else "")
        _say(f"{why}: stopping every process of run {cfg.run}; each writes its checkpoint")
        t0 = time.monotonic()
        run.stop()
        events.emit("stopped", seconds=round(time.monotonic() - t0, 2), reason=why)
        code, state, reason = EXIT_INTERRUPTED, "stopped", why
        if requeue and restarts >= ns.max_requeues:
            reason += f"; not requeued: requeued {restarts} times already (--max-requeues {ns.max_requeues}); " \
                      "go on with --resume"
            requeue = False
            events.emit("requeue_cap", restarts=restarts)
        elif requeue:
            state = "requeued"
    finally:
        if guard_proc is not None and guard_proc.poll() is None:  # through Slurm, as every task (SlurmRun.stop)
            subprocess.run(["scancel", "--signal=TERM", job], capture_output=True)
            try:
                guard_proc.wait(10)
            except subprocess.TimeoutExpired:
                guard_proc.kill()
    ended = {"run": cfg.run, "exit": code, "state": "complete" if code == 0 else state, "reason": reason,
             "wall_s": round(time.monotonic() - started, 1), "slurm_job": job, "restart": restarts,
             "command": [sys.executable, "-m", "deploy.slurm", *argv], "commit": commit_of(ROOT),
             "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "lost_nodes": sorted(run.lost)}
    if code == 0:
        ended.update(degraded_fields(cfg.run_path()))
        ended.update(log_audit(cfg.run_path()))
    record.write(ended, complete=code == 0)
    if requeue and not record.fenced():
        _say(f"requeueing job {job}; it goes on from the checkpoints")
        events.emit("requeued", restart=restarts)
        subprocess.run(["scontrol", "requeue", job])
    return code


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--guard"]:
        return guard(argv[1:])
    if argv[:1] == ["--where"]:
        ns, _ = split(argv[1:])
        print(where_here(ns.interface))
        return 0
    if "-h" in argv or "--help" in argv:
        print(SLURM_HELP)
        print()
        parse(RunConfig, launch.DESCRIPTION, ["--help"], prog=PROG)
    if launch._on_command_line(argv, "--id"):
        fail(f"--id is chosen by {PROG} (0..N-1)", EXIT_BAD_INPUT)
    ns, _ = split(argv)
    if ns.in_job:
        return in_job(argv)
    if os.environ.get("SLURM_JOB_ID"):  # inside an allocation: run here, in its nodes
        return in_job([*argv, "--in-job"])
    submit(argv)
    return 0


def cli() -> int:
    return main()


if __name__ == "__main__":
    raise SystemExit(main())
