"""A grid on a Slurm cluster: each run of the grid its own sbatch job (deploy/slurm.py), and the state of
every run from squeue, sacct and the run folders.

    python -m experiments run GRID.toml --slurm [--jobs J] [SLURM FLAGS]    submit what is left
    python -m experiments status GRID.toml [--out DIR]                      queued, running, complete, failed

One job per run, written as a plain batch script (`<run folder>/slurm/job.sh`): a run is a job of many
processes placed on its own nodes, and the script shows exactly what it runs. `--jobs J` caps the
grid's jobs that run at once through Slurm itself: run k of the submission gets job name
`ipe-<grid>-<k mod J>` and `--dependency=singleton`, so at most one job of each name runs at a time
and nothing has to stay on the login node to hand out slots. Submitting again submits only the runs
that are neither complete nor queued or running; an interrupted one (cancelled, preempted, failed)
goes on from its checkpoints where its chief left one, and starts afresh otherwise.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from experiments.grid import MARKER, Grid, RunSpec, marker_of
from experiments.runner import Runner, _hms, run_progress
from proto.runinfo import commit_of

ACTIVE = {"PENDING": "queued", "CONFIGURING": "running", "RUNNING": "running", "COMPLETING": "running",
          "REQUEUED": "queued", "REQUEUE_HOLD": "queued", "REQUEUE_FED": "queued", "SUSPENDED": "queued",
          "RESIZING": "running", "SIGNALING": "running", "STAGE_OUT": "running"}


def job_of(folder: Path) -> str | None:
    try:
        return str(json.loads((folder / "slurm" / "job.json").read_text())["job"])
    except (OSError, ValueError, KeyError):
        return None


class QueueUnknown(Exception):
    """squeue failed (slurmctld does not answer, ...): no job's state is known, so nothing may be decided
    from its absence."""


def queue_states(jobs: list[str]) -> dict[str, str]:
    """{job id: squeue's state} of those still in the queue; QueueUnknown when squeue fails."""
    if not jobs:
        return {}
    try:
        p = subprocess.run(["squeue", "-h", "-j", ",".join(jobs), "-o", "%i %T"], capture_output=True, text=True,
                           timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise QueueUnknown(str(exc)) from None
    # squeue -j with a job id it no longer knows exits 1 with "Invalid job id specified"; with several ids
    # it lists those it knows. Any other failure leaves every state unknown.
    if p.returncode != 0 and "Invalid job id" not in p.stderr:
        raise QueueUnknown((p.stderr or p.stdout).strip() or f"squeue exited with {p.returncode}")
    out = {}
    for line in p.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2:
            out[parts[0]] = parts[1]
    return out


def sacct_exit(job: str) -> str | None:
    """sacct's state and exit code of a job that left the queue (None where there is no accounting)."""
    p = subprocess.run(["sacct", "-n", "-X", "-j", job, "-o", "State,ExitCode", "-P"], capture_output=True,
                       text=True)
    line = p.stdout.strip().splitlines()[:1]
    return line[0].replace("|", ", exit ") if p.returncode == 0 and line else None


@dataclass
class RunState:
    spec: RunSpec
    state: str  # "not submitted", "queued", "running", "complete", "degraded", "failed", "unknown"
    job: str | None = None
    steps: int = 0
    eta_s: float | None = None
    detail: str = ""


def _tail(path: Path, n: int = 3) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-n:])
    except OSError:
        return ""


def states(runner: Runner) -> list[RunState]:
    """Every run's state. A run whose job's state squeue could not give is "unknown" (never "failed": a
    job that may be running is not submitted again, and its folder is not moved)."""
    specs = runner.grid.runs()
    jobs = {s.name: job_of(runner.folder(s)) for s in specs}
    try:
        queued: dict[str, str] | None = queue_states([j for j in jobs.values() if j is not None])
        why = ""
    except QueueUnknown as exc:
        queued, why = None, str(exc)
    out = []
    for spec in specs:
        folder, job = runner.folder(spec), jobs[spec.name]
        steps, _ = run_progress(folder)
        marker = marker_of(folder)
        if runner.complete(spec):
            counted = "degraded, counted (count_degraded)" if marker and marker.get("degraded") else ""
            out.append(RunState(spec, "complete", job, steps, detail=counted))
        elif marker is not None:  # exit 0, fewer learners at the end than asked
            lost = marker.get("lost_nodes") or []
            out.append(RunState(spec, "degraded", job, steps, detail=(
                f"{len(marker.get('learners_finished') or [])} of {marker.get('learners')} learners reached the end"
                + (f" (lost nodes {', '.join(lost)})" if lost else "") + "; not counted (count_degraded = true)")))
        elif job is not None and queued is None:
            out.append(RunState(spec, "unknown", job, steps, detail=f"squeue failed: {why}"))
        elif job is not None and queued is not None and job in queued:
            st = RunState(spec, ACTIVE.get(queued[job], "queued"), job, steps, detail=queued[job].lower())
            if st.state == "running":
                st.eta_s = _eta(folder, steps, spec.env_steps)
            out.append(st)
        elif job is not None:
            try:
                ended = json.loads((folder / "slurm" / "exit.json").read_text())
                why = f"exit {ended['exit']}" + (f", {ended['state']}" if ended.get("state") else "") \
                    + (f": {ended['reason']}" if ended.get("reason") else "") \
                    + (" (resumable from its checkpoints)" if ended["exit"] == 130 else "")
            except (OSError, ValueError, KeyError):
                why = sacct_exit(job) or "no exit recorded (the job was killed)"
            tail = _tail(folder / "chief.log") or _tail(folder / "slurm" / f"job-{job}.out")
            out.append(RunState(spec, "failed", job, steps, detail=f"{why}; {tail}"))
        else:
            out.append(RunState(spec, "not submitted", None, steps))
    return out


def _eta(folder: Path, steps: int, budget: int) -> float | None:
    """Seconds left at the speed since this attempt started (its attempt.json)."""
    try:
        started = json.loads((folder / "attempt.json").read_text())["started_unix"]
    except (OSError, ValueError, KeyError):
        return None
    elapsed = time.time() - started
    return elapsed * (budget - steps) / steps if steps > 0 and elapsed > 0 else None


def submit_grid(runner: Runner, slurm_argv: list[str], jobs: int | None, say=print) -> int:
    """Submit every run that is neither complete nor queued or running; 0, or sbatch's failure."""
    from deploy import slurm

    slurm.need_slurm("sbatch")
    submitted = 0
    now = states(runner)
    unknown = [st for st in now if st.state == "unknown"]
    if unknown:  # a job that may still run is never submitted twice, nor its folder moved
        say(f"grid {runner.grid.name}: squeue failed ({unknown[0].detail.removeprefix('squeue failed: ')}); "
            f"the state of {len(unknown)} runs' jobs is not known: nothing submitted")
        return 1
    for st in now:
        if st.state in ("complete", "queued", "running"):
            continue
        spec = st.spec
        resume = runner.resumable(spec) and st.state != "degraded"  # a degraded run is over: afresh
        if not resume:
            runner._clear_interrupted(spec)
        extra: list[str] = []
        argv = [*slurm_argv, *spec.args(), "--run", spec.name, "--run-dir", str(runner.runs_dir)]
        if jobs:
            argv += ["--job-name", f"ipe-{runner.grid.name}-{submitted % jobs}"]
            extra.append("--dependency=singleton")
        if resume:
            argv.append("--resume")
        job, _ = slurm.submit(argv, extra, say=lambda _line: None)
        (runner.folder(spec) / "attempt.json").write_text(json.dumps(
            {"command": ["python", "-m", "deploy.slurm", *argv], "slurm_job": job, "commit": commit_of(),
             "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "started_unix": time.time()}, indent=2) + "\n")
        runner.say(f"{spec.name}: job {job} submitted" + (" (going on from its checkpoints)" if resume else ""))
        say(f"{spec.name}: job {job}" + (", resumed from its checkpoints" if resume else ""))
        submitted += 1
    say(f"grid {runner.grid.name}: {submitted} jobs submitted")
    return 0


def show(runner: Runner) -> int:
    """A table of every run's state; 0 when every run is complete."""
    rows = states(runner)
    width = max(len(r.spec.name) for r in rows)
    for r in rows:
        line = f"{r.spec.name:<{width}}  {r.state:<13}"
        if r.job:
            line += f"  job {r.job:<8}"
        if r.state in ("running", "failed", "queued", "unknown") or r.steps:
            line += f"  {r.steps:>9,} of {r.spec.env_steps:,} env steps"
        if r.state == "running":
            line += f"  ETA {_hms(r.eta_s)}"
        if r.detail:
            line += f"  {r.detail}"
        print(line)
    counts = {s: sum(r.state == s for r in rows)
              for s in ("complete", "running", "queued", "unknown", "degraded", "failed", "not submitted")}
    print(f"grid {runner.grid.name}: " + ", ".join(f"{n} {s}" for s, n in counts.items() if n))
    return 0 if counts["complete"] == len(rows) else 1


def runner_for(grid: Grid, out: Path) -> Runner:
    return Runner(grid, out, cores=1, jobs=1)


__all__ = ["MARKER", "show", "states", "submit_grid", "runner_for"]
