"""One run over the nodes of a Slurm allocation (`ipe-slurm`, `deploy/slurm.sh`).

From a login node, `ipe-slurm [SLURM FLAGS] [RUN FLAGS]` checks the run's flags and that the nodes
asked for hold its learners, writes the job's batch script into the run folder and submits it with
sbatch. Inside an allocation (salloc, or a batch script of one's own: SLURM_JOB_ID is set) it runs the
run in that allocation instead. Either way the job's payload is `python -m deploy.slurm --in-job`:

- the allocation's first node runs the replay server (the run's Zenoh router) and the chief; the
  learners are spread over the other nodes, `--learners-per-node` each (`--head-learners` of them on
  the first node too), each process its own srun step;
- the endpoint is the first node's address as Slurm knows it (its NodeAddr), resolved inside the job,
  with a free port; it goes into the run folder's config.json, where ipe-watch and ipe-play find it;
- a step that dies is started again from its checkpoint, with local.sh's restart limits; a node that
  is lost takes its learners with it and the run goes on without them, spending its budget;
- before the time limit (--signal-before, s) and on preemption every process checkpoints; at the
  time limit the job requeues itself, and a requeued job goes on from the checkpoints in the same
  run folder (--resume).

One srun step per process (not one `srun --multi-prog`): a step that dies can be started again on its
own, and each process keeps its own log file and exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from deploy import launch  # noqa: E402
from proto import RunConfig  # noqa: E402
from proto.runtime import EXIT_BAD_INPUT, EXIT_INTERRUPTED, fail, parse  # noqa: E402

PROG = "ipe-slurm"
MARKER = "complete.json"  # what experiments/runner.py counts as a complete run


def _say(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Layout:
    """Where a run's processes go in an allocation of `nodes` nodes."""

    nodes: int
    per_node: int  # learners on each node after the first
    head: int = 0  # learners on the first node, beside the replay server and the chief

    @property
    def capacity(self) -> int:
        return self.head + (self.nodes - 1) * self.per_node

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
    ap.add_argument("--learners-per-node", type=int, default=1)
    ap.add_argument("--head-learners", type=int, default=0)
    ap.add_argument("--gpus-per-learner", type=int, default=0)
    ap.add_argument("--signal-before", type=int, default=120)
    ap.add_argument("--secure")
    ap.add_argument("--job-name")
    ap.add_argument("--shared", action="store_true")
    ap.add_argument("--sbatch", action="append", default=[])
    ap.add_argument("--in-job", action="store_true")
    return ap


SLURM_HELP = """Slurm flags (the others are the run's, as deploy/local.sh takes them):
  --nodes N               nodes of the job (default: the learners' need)
  --learners-per-node L   learners on each node after the first (default 1)
  --head-learners K       learners on the first node, beside the replay server and the chief (default 0)
  --partition P, --time T, --account A, --job-name NAME   as sbatch takes them
  --gpus-per-learner G    G GPUs for each learner (--gres=gpu:L*G a node, srun --gpus=G a learner) and
                          --device cuda (untested: the test cluster has no GPU)
  --shared                share the nodes with other jobs (default: --exclusive, the nodes' cores for
                          the run; with --shared, ask for cores with --sbatch=--cpus-per-task=C)
  --signal-before S       checkpoint and requeue S s before the time limit (default 120)
  --secure DIR            deploy/secure.py's output: TLS, a password per process, access control
  --sbatch ARG            one more sbatch argument, passed as it is (repeat it)
Inside an allocation (salloc, or a batch script of one's own) the run runs there, in its nodes."""


def split(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """The Slurm flags and the run's flags."""
    ns, rest = slurm_parser().parse_known_args(argv)
    if ns.learners_per_node < 1 or ns.head_learners < 0 or ns.gpus_per_learner < 0 or ns.signal_before < 0:
        fail("--learners-per-node must be >= 1; --head-learners, --gpus-per-learner and --signal-before >= 0",
             EXIT_BAD_INPUT)
    if ns.nodes is not None and ns.nodes < 1:
        fail(f"--nodes must be at least 1, got {ns.nodes}", EXIT_BAD_INPUT)
    return ns, rest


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


def batch_script(cfg: RunConfig, ns: argparse.Namespace, flags: list[str], nodes: int,
                 python: str = sys.executable) -> str:
    """The job's batch script: sbatch's options, then the payload (`python -m deploy.slurm --in-job`)."""
    folder = cfg.run_path() / "slurm"
    opts = [f"--job-name={ns.job_name or 'ipe-' + cfg.run}", f"--nodes={nodes}",
            *([] if ns.shared else ["--exclusive"]),  # the nodes' cores for the learners' updates
            f"--output={folder}/job-%j.out", "--open-mode=append",
            "--requeue",  # a preempted job comes back (and this one requeues itself at its time limit)
            "--no-kill",  # a lost node is a lapse of its learners, not the end of the run
            f"--signal=B:USR1@{ns.signal_before}"]
    for key in ("partition", "time", "account"):
        if getattr(ns, key):
            opts.append(f"--{key}={getattr(ns, key)}")
    if ns.gpus_per_learner:  # every node the most learners any node holds: srun hands G to each learner step
        opts.append(f"--gres=gpu:{max(ns.learners_per_node, ns.head_learners) * ns.gpus_per_learner}")
    payload = [python, "-m", "deploy.slurm", "--in-job", f"--learners-per-node={ns.learners_per_node}",
               f"--head-learners={ns.head_learners}", f"--gpus-per-learner={ns.gpus_per_learner}",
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

    refuse_bad_input(cfg)
    if (cfg.run_path() / "config.json").exists() and not cfg.resume:
        fail(f"{cfg.run_path()} holds run {cfg.run} already: --resume to go on with it, or another --run",
             EXIT_BAD_INPUT)
    nodes = ns.nodes or 1 + -(-max(cfg.learners - ns.head_learners, 0) // ns.learners_per_node)
    Layout(nodes, ns.learners_per_node, ns.head_learners).check(cfg.learners)
    folder = cfg.run_path() / "slurm"
    folder.mkdir(parents=True, exist_ok=True)
    script = folder / "job.sh"
    script.write_text(batch_script(cfg, ns, flags, nodes))
    job = sbatch(script, list(extra_sbatch))
    (folder / "job.json").write_text(json.dumps({"job": job, "submitted": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                                 "script": str(script)}, indent=2) + "\n")
    say(f"run {cfg.run}: job {job} submitted ({nodes} nodes); files in {cfg.run_path()}/, the job's own "
        f"output in {folder}/job-{job}.out")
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


def free_port() -> int:
    """A port free on this node now (the batch script runs on the job's first node)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


class SlurmRun(launch.Run):
    """launch.Run whose processes are srun steps, each on its node of the allocation."""

    def __init__(self, cfg: RunConfig, argv: list[str], nodes: list[str], layout: Layout, gpus: int):
        super().__init__(cfg, argv)
        self.nodes, self.layout, self.gpus = nodes, layout, gpus

    def other_endpoint(self) -> str:
        return f"{self.cfg.endpoint.rpartition(':')[0]}:{free_port()}"

    def node(self, role: launch.Role) -> str:
        if role.module != "learner":
            return self.nodes[0]
        return self.nodes[self.layout.node_of(int(role.extra[-1]))]

    def command(self, role: launch.Role, args: list[str]) -> list[str]:
        step = ["srun", "--overlap", "--nodes=1", "--ntasks=1", f"--nodelist={self.node(role)}",
                f"--job-name={role.name}", "--kill-on-bad-exit=0", "--quiet"]
        if role.module == "learner" and self.gpus:
            step.append(f"--gpus={self.gpus}")
        return [*step, *args]


class Requeue(Exception):
    """SIGUSR1: the time limit is near; checkpoint everything and requeue the job."""


def in_job(argv: list[str]) -> int:
    ns, rest = split(argv)
    job = os.environ.get("SLURM_JOB_ID")
    if job is None:
        fail("--in-job runs inside a Slurm job (SLURM_JOB_ID is not set)", EXIT_BAD_INPUT)
    need_slurm("srun")
    nodes = hostnames(os.environ["SLURM_JOB_NODELIST"])
    layout = Layout(len(nodes), ns.learners_per_node, ns.head_learners)
    cfg = resolved(rest)
    layout.check(cfg.learners)
    from proto import checkpoint

    restarts = int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0)
    resume = checkpoint.find(cfg.run_path() / "checkpoints" / "chief") is not None
    # A port the system hands out as free (jobs that share a node never race for one default port), on
    # the first node's address; taken between the check and the bind, another one (launch.supervise).
    base = f"{'tls' if cfg.zenoh_config else 'tcp'}/{node_addr(nodes[0])}"
    cfg.endpoint = f"{base}:{free_port()}"
    cfg.resume = resume
    flags = [*_without([a for a in rest if a != "--resume"], "--run", "--run-dir", "--endpoint"), "--run", cfg.run,
             "--run-dir", cfg.run_dir, *(["--resume"] if resume else []), "--endpoint", cfg.endpoint]
    (cfg.run_path() / "slurm").mkdir(parents=True, exist_ok=True)
    cfg.write(cfg.run_path() / "config.json")
    placed = {i: nodes[layout.node_of(i)] for i in range(cfg.learners)}
    _say(f"job {job} (restart {restarts}) on {','.join(nodes)}: replay server and chief on {nodes[0]}, learners "
         + ", ".join(f"{i}@{n}" for i, n in placed.items()) + f"; endpoint {cfg.endpoint}"
         + ("; going on from the run's checkpoints" if resume else ""))
    launch.NAME = PROG
    run = SlurmRun(cfg, flags, nodes, layout, ns.gpus_per_learner)
    run.chose_endpoint = True
    started = time.monotonic()

    def interrupted(signum, _frame) -> None:
        raise Requeue if signum == signal.SIGUSR1 else launch.Interrupted

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
        signal.signal(s, interrupted)
    try:
        code = launch.supervise(run)
    except (launch.Interrupted, Requeue) as exc:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
            signal.signal(s, signal.SIG_IGN)
        _say(f"stopping every process of run {cfg.run}: each writes its checkpoint")
        run.stop()
        code = EXIT_INTERRUPTED
        if isinstance(exc, Requeue):
            _say(f"the time limit is near: requeueing job {job}; it goes on from the checkpoints")
            subprocess.run(["scontrol", "requeue", job])
    from experiments.runner import commit_of

    ended = {"run": cfg.run, "exit": code, "wall_s": round(time.monotonic() - started, 1), "slurm_job": job,
             "restart": restarts, "command": [sys.executable, "-m", "deploy.slurm", *argv],
             "commit": commit_of(ROOT), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (cfg.run_path() / "slurm" / "exit.json").write_text(json.dumps(ended, indent=2) + "\n")
    if code == 0:
        (cfg.run_path() / MARKER).write_text(json.dumps(ended, indent=2) + "\n")
    return code


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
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
