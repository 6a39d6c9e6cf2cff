"""`python -m experiments tune STUDY.toml`: a hyperparameter search with Optuna over real runs.

A study file names the search; every trial is one run of `deploy/local.sh` with the study's `[base]`
flags and the trial's values of the `[space]` flags (any run flag: `d-search`, `rho`, `period`, ...):

    [study]
    name = "pendulum-rho"
    storage = "postgresql+psycopg://ipe@db-host:5432/optuna"  # or "sqlite:///pendulum.db" on one machine
    objective = "auc"      # the mean of the curve's max_return over its rows (results/README.md), or "final"
    trials = 20            # trials to finish (complete or pruned); K workers may pass it by K - 1
    workers = 2            # trials at once on this machine (each its own worker process)
    retries = 1            # a trial whose worker died is tried again this many times
    heartbeat_s = 10       # how often a running trial says it is alive; one unheard for grace_s (60)
                           # is its dead worker's
    seed = 0               # the sampler's

    [pruner]               # Optuna's MedianPruner, fed by the curve's rows as the run writes them
    startup_trials = 2     # no pruning before this many trials finished
    warmup_rows = 1        # nor before this many curve rows of the trial

    [base]
    env = "InvertedPendulum-v5"
    env-steps = 20000

    [space]
    rho = { low = 1.5, high = 4.0, log = true }
    period = { choices = [100, 250, 500] }
    d-search = { low = 0.01, high = 0.1 }

    [[enqueue]]            # trials to run first, with these values (the paper's, say), before the sampler's
    rho = 2.0
    period = 250
    d-search = 0.04

With `--slurm [SLURM FLAGS]` every trial is a Slurm job of its own, submitted through ipe-slurm
(deploy/slurm.py) with those flags; the workers stay on this machine, submit, read the job's curve.csv
on the shared filesystem, and cancel a pruned trial's job. Workers share the study through its
storage, so more of them can run on other machines (`python -m experiments tune STUDY.toml --worker`,
the same study file): a database server, PostgreSQL, is what several hosts can share; SQLite on a
shared filesystem is not (its locks do not hold there). Each worker's heartbeat is in the storage: a
trial whose worker stops beating for grace_s is marked failed by a live worker (each looks while its
own trial runs), its Slurm job cancelled, and tried again with the same values (Optuna's
RetryHeartbeatStaleTrialCallback). At the end the best trial's flags go to
`<out>/best.toml`, which `deploy/local.sh --config <out>/best.toml` runs again; `--status` prints the
study. optuna-dashboard shows it live: `optuna-dashboard postgresql+psycopg://...`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from experiments.grid import GridError, flag_args
from experiments.report import FINAL_POINTS
from experiments.runner import _die_with_parent, check_run_flags, free_port

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
HEARTBEAT_S = 10  # each running trial's heartbeat in the storage (the study's heartbeat_s)
GRACE_S = 60  # a trial unheard this long is its dead worker's: failed, and tried again (grace_s)
POLL_S = 0.5  # how often a worker reads its run's curve.csv (the rows it reports to the pruner)
STOP_S = 60.0  # a pruned run's local.sh stops its processes within this (SIGINT, then SIGKILL)
SQUEUE_S = 5.0  # how often a worker asks squeue about its trial's job (slurmctld serves every user)
CANCEL_S = 120.0  # a cancelled trial's job leaves the queue within this (its processes checkpoint first)


@dataclass
class Study:
    name: str
    storage: str
    objective: str = "auc"
    trials: int = 10
    workers: int = 1
    retries: int = 1
    seed: int = 0
    heartbeat_s: int = HEARTBEAT_S
    grace_s: int = GRACE_S
    startup_trials: int = 2
    warmup_rows: int = 1
    base: dict[str, Any] = field(default_factory=dict)
    space: dict[str, dict[str, Any]] = field(default_factory=dict)
    enqueue: list[dict[str, Any]] = field(default_factory=list)
    source: str = ""


def load_study(path: Path) -> Study:
    """The study file, checked: one GridError naming what is wrong."""
    try:
        text = path.read_text()
        doc = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise GridError(f"{path}: {exc}") from exc
    s, pruner = doc.get("study", {}), doc.get("pruner", {})
    unknown = set(doc) - {"study", "pruner", "base", "space", "enqueue"}
    if unknown:
        raise GridError(f"{path}: unknown table(s) {', '.join(sorted(unknown))}")
    for key in ("name", "storage"):
        if not isinstance(s.get(key), str) or not s[key]:
            raise GridError(f"{path}: [study] needs {key} = \"...\"")
    study = Study(name=s["name"], storage=s["storage"], objective=s.get("objective", "auc"),
                  trials=int(s.get("trials", 10)), workers=int(s.get("workers", 1)), retries=int(s.get("retries", 1)),
                  seed=int(s.get("seed", 0)), heartbeat_s=int(s.get("heartbeat_s", HEARTBEAT_S)),
                  grace_s=int(s.get("grace_s", GRACE_S)), startup_trials=int(pruner.get("startup_trials", 2)),
                  warmup_rows=int(pruner.get("warmup_rows", 1)), base=dict(doc.get("base", {})),
                  space=dict(doc.get("space", {})), enqueue=list(doc.get("enqueue", [])), source=text)
    if study.objective not in ("auc", "final"):
        raise GridError(f"{path}: objective must be \"auc\" or \"final\", got {study.objective!r}")
    if not study.space:
        raise GridError(f"{path}: [space] is empty: nothing to search")
    for name, spec in study.space.items():
        if not isinstance(spec, dict) or not ("choices" in spec or {"low", "high"} <= set(spec)):
            raise GridError(f"{path}: [space] {name} needs choices = [...] or low and high")
        if name in study.base:
            raise GridError(f"{path}: {name} is in both [base] and [space]")
    for fixed in study.enqueue:
        if set(fixed) - set(study.space):
            raise GridError(f"{path}: [[enqueue]] sets {', '.join(sorted(set(fixed) - set(study.space)))}, "
                            "not in [space]")
    _check_flags(path, study)
    if not 0 < study.heartbeat_s < study.grace_s:
        raise GridError(f"{path}: heartbeat_s must be above 0 and below grace_s")
    if study.trials < 1 or study.workers < 1:
        raise GridError(f"{path}: trials and workers must be at least 1")
    return study


def _check_flags(path: Path, study: Study) -> None:
    """[base] with each [space] flag at its first choice or its low end parses as a run's flags, before
    any trial starts (a typo would otherwise fail every trial)."""
    probe = {**study.base, **{k: (v["choices"][0] if "choices" in v else v["low"]) for k, v in study.space.items()}}
    check_run_flags([a for key, value in probe.items() for a in flag_args(key, value)], str(path))


def _suggest(trial, name: str, spec: dict[str, Any]):
    if "choices" in spec:
        return trial.suggest_categorical(name, list(spec["choices"]))
    low, high, log = spec["low"], spec["high"], bool(spec.get("log", False))
    if isinstance(low, int) and isinstance(high, int) and not spec.get("float", False):
        return trial.suggest_int(name, low, high, log=log)
    return trial.suggest_float(name, float(low), float(high), log=log)


def _rows(curve: Path) -> list[float]:
    """max_return of each complete row of a run's curve.csv so far."""
    try:
        lines = curve.read_text().splitlines()[1:]
    except OSError:
        return []
    out = []
    for line in lines:
        parts = line.split(",")
        try:
            out.append(float(parts[2]))
        except (IndexError, ValueError):
            break  # a row still being written
    return out


def score(values: list[float], objective: str) -> float:
    """The declared objective over the curve's rows so far: their mean (auc) or the last FINAL_POINTS' (final)."""
    if not values:
        return -math.inf
    chosen = values if objective == "auc" else values[-FINAL_POINTS:]
    return sum(chosen) / len(chosen)


class RunFailed(RuntimeError):
    """A trial's run ended with an exit code other than 0: the trial fails (it is not retried)."""


class LocalRun:
    """A trial's run on this machine: deploy/local.sh, in a session of its own."""

    def __init__(self, flags: list[str], runs: Path, name: str):
        cmd = ["bash", str(ROOT / "deploy" / "local.sh"), "--run", name, "--run-dir", str(runs),
               "--endpoint", f"tcp/127.0.0.1:{free_port()}", *flags]
        with open(runs / f"{name}.out", "w") as log:
            self.p = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                      preexec_fn=_die_with_parent)
        self.folder = runs / name

    def ended(self) -> bool:
        return self.p.poll() is not None

    def stop(self) -> None:
        p = self.p
        if p.poll() is not None:
            return
        try:
            os.killpg(p.pid, signal.SIGINT)  # local.sh stops every process of its run
            p.wait(STOP_S)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()

    def failure(self) -> str | None:
        return None if self.p.returncode == 0 else f"exited with {self.p.returncode} (see {self.folder})"


class SlurmRun:
    """A trial's run as a Slurm job of its own, through ipe-slurm's submission (deploy/slurm.py): the job
    runs on the cluster's nodes and writes the run folder on the shared filesystem, where the worker reads
    it. A job that squeue cannot tell about is taken as still there: a slurmctld that does not answer
    for a while ends no trial."""

    def __init__(self, slurm_argv: list[str], flags: list[str], runs: Path, name: str):
        from deploy import slurm

        try:
            self.job, _ = slurm.submit([*slurm_argv, *flags, "--run", name, "--run-dir", str(runs)],
                                       say=lambda _line: None)
        except SystemExit as exc:  # ipe-slurm said why on stderr
            raise RunFailed(f"ipe-slurm did not submit run {name} (exit {exc.code})") from None
        self.folder, self.gone, self.asked = runs / name, False, 0.0

    def ended(self) -> bool:
        from experiments.slurmgrid import ACTIVE, QueueUnknown, queue_states

        if self.gone or time.monotonic() - self.asked < SQUEUE_S:
            return self.gone
        self.asked = time.monotonic()
        try:
            state = queue_states([self.job]).get(self.job)
        except QueueUnknown:
            return False
        self.gone = state not in ACTIVE  # left the queue (or ended and still listed)
        return self.gone

    def stop(self) -> None:
        if self.gone:
            return
        cancel(self.job)
        deadline = time.monotonic() + CANCEL_S
        while not self.ended() and time.monotonic() < deadline:
            time.sleep(1.0)  # the job's processes checkpoint and stop: squeue is all there is to ask

    def failure(self) -> str | None:
        try:
            ended = json.loads((self.folder / "slurm" / "exit.json").read_text())
        except (OSError, ValueError):
            return f"job {self.job} ended with no exit recorded (see {self.folder}/slurm/)"
        if ended.get("exit") == 0:
            return None
        return f"job {self.job} ended with {ended.get('exit')}: {ended.get('reason', '')} (see {self.folder})"


def cancel(job: str) -> None:
    """scancel a trial's job; a job already gone is no error."""
    if shutil.which("scancel"):
        subprocess.run(["scancel", job], capture_output=True, timeout=60)


def run_trial(study: Study, out: Path, trial, slurm_argv: list[str] | None = None) -> float:
    """One trial: its run, its curve's rows reported to the pruner as they come; the objective. While it
    runs, trials of dead workers are failed (and tried again) every heartbeat: a Slurm trial can last
    hours, and its dead worker's job must not hold the cluster that long."""
    import optuna

    params = {name: _suggest(trial, name, spec) for name, spec in study.space.items()}
    name = f"{study.name}-{trial.number}"
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    flags = [a for key, value in {**study.base, **params}.items() for a in flag_args(key, value)]
    trial.set_user_attr("run", name)
    run = LocalRun(flags, runs, name) if slurm_argv is None else SlurmRun(slurm_argv, flags, runs, name)
    # Always set: a retried trial's attrs are its first try's, whose job is not this one's.
    trial.set_user_attr("slurm_job", run.job if isinstance(run, SlurmRun) else "")
    reported, looked = 0, time.monotonic()
    try:
        while True:
            ended = run.ended()
            values = _rows(run.folder / "curve.csv")
            for k in range(reported, len(values)):
                trial.report(score(values[:k + 1], study.objective), step=k + 1)
                reported = k + 1
                if trial.should_prune():
                    raise optuna.TrialPruned(f"pruned at curve row {k + 1}")
            if ended:
                break
            if time.monotonic() - looked > study.heartbeat_s:
                optuna.storages.fail_stale_trials(trial.study)
                looked = time.monotonic()
            time.sleep(POLL_S)  # a run's curve.csv grows on disk: there is nothing to block on
    finally:
        run.stop()
    why = run.failure()
    if why is not None:
        raise RunFailed(f"run {name} {why}")
    return score(values, study.objective)


class StaleTrial:
    """A dead worker's trial, found by its stale heartbeat: its Slurm job cancelled (a local run died with
    its worker), then tried again with the same values (Optuna's RetryHeartbeatStaleTrialCallback)."""

    def __init__(self, retries: int):
        from optuna.storages import RetryHeartbeatStaleTrialCallback

        self.retry = RetryHeartbeatStaleTrialCallback(max_retry=retries)

    def __call__(self, study, trial) -> None:
        job = trial.user_attrs.get("slurm_job")
        if job:
            cancel(job)
            print(f"trial {trial.number}'s worker is gone: its job {job} cancelled", file=sys.stderr, flush=True)
        self.retry(study, trial)


def _storage(study: Study):
    import warnings

    import optuna

    # Heartbeats and their retry are "experimental" in Optuna's words; they are what this relies on.
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna.storages.RDBStorage(study.storage, heartbeat_interval=study.heartbeat_s, grace_period=study.grace_s,
                                      heartbeat_stale_trial_callback=StaleTrial(study.retries))


def open_study(study: Study, create: bool = False):
    """The study from its storage; `create`: made if new, with its [[enqueue]] trials (once: the command
    does it before it starts its workers)."""
    import optuna

    s = optuna.create_study(study_name=study.name, storage=_storage(study), direction="maximize",
                               load_if_exists=True, sampler=optuna.samplers.TPESampler(seed=study.seed),
                               pruner=optuna.pruners.MedianPruner(n_startup_trials=study.startup_trials,
                                                                  n_warmup_steps=study.warmup_rows - 1))
    if create and not s.get_trials(deepcopy=False):
        for fixed in study.enqueue:
            s.enqueue_trial(fixed)
    return s


def _finished(s) -> int:
    from optuna.trial import TrialState

    return len(s.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def worker(study: Study, out: Path, slurm_argv: list[str] | None = None) -> int:
    """Trials one after another until the study holds `trials` finished ones (each a Slurm job of its own
    with `slurm_argv`, ipe-slurm's flags; on this machine without)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    s = open_study(study)
    most = study.trials * (study.retries + 2)  # a run that fails every time must not loop for ever
    while _finished(s) < study.trials:
        if len(s.get_trials(deepcopy=False)) >= most:
            print(f"error: study {study.name}: {most} trials and only {_finished(s)} finished", file=sys.stderr)
            return 1
        # One trial a call: Optuna fails the trials of dead workers (stale heartbeats) as each starts.
        s.optimize(lambda t: run_trial(study, out, t, slurm_argv), n_trials=1, catch=(RunFailed,), gc_after_trial=False)
    return 0


def write_best(study: Study, out: Path) -> Path | None:
    """The best trial's flags, [base] with its values, as a config file for `deploy/local.sh --config`."""
    s = open_study(study)
    try:
        best = s.best_trial
    except ValueError:  # no complete trial
        return None
    flags = {**study.base, **best.params}
    lines = [f"# study {study.name}, trial {best.number}: {study.objective} {best.value:.6g}"]
    for key, value in flags.items():
        lines.append(f"{key} = {_toml(value)}")
    path = out / "best.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def status(study: Study) -> str:
    from optuna.storages import RetryHeartbeatStaleTrialCallback

    s = open_study(study)
    rows = [f"study {study.name} ({study.storage.split('://')[0]}): {_finished(s)} of {study.trials} trials finished"]
    for t in s.get_trials(deepcopy=False):
        retried = RetryHeartbeatStaleTrialCallback.retried_trial_number(t)
        value = "" if t.value is None else f" {study.objective} {t.value:.6g}"
        steps = f" rows {max(t.intermediate_values)}" if t.intermediate_values else ""
        again = f" (again: trial {retried})" if retried is not None else ""
        job = f" job {t.user_attrs['slurm_job']}" if t.user_attrs.get("slurm_job") else ""
        rows.append(f"  trial {t.number:3d} {t.state.name:8s}{value}{steps}{again}{job} {t.params}")
    try:
        rows.append(f"best: trial {s.best_trial.number}, {study.objective} {s.best_value:.6g}, {s.best_params}")
    except ValueError:
        rows.append("best: none yet")
    return "\n".join(rows)


def _check_slurm(slurm_argv: list[str]) -> None:
    """ipe-slurm's flags, before any trial is submitted: a run's flag here would be every trial's, behind
    the study's back."""
    from deploy import slurm

    slurm.need_slurm("sbatch")
    _, rest = slurm.split(slurm_argv)
    if rest:
        raise GridError(f"not ipe-slurm flags: {' '.join(rest)} (a run's flags go in the study's [base] or [space])")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments tune", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", type=Path, help="the study's TOML file")
    ap.add_argument("--out", type=Path, help="where the trials' runs and best.toml go (default runs/tune/<name>)")
    ap.add_argument("--workers", type=int, help="trials at once on this machine (default: the study's)")
    ap.add_argument("--worker", action="store_true", help="be one worker (what the command starts K of; "
                    "also what another machine runs)")
    ap.add_argument("--status", action="store_true", help="print the study's trials and its best, and exit")
    ap.add_argument("--slurm", action="store_true", help="every trial a Slurm job of its own (ipe-slurm); the "
                    "flags this command does not know go to ipe-slurm (--partition, --time, --nodes, ...)")
    args, slurm_argv = ap.parse_known_args(argv)
    if slurm_argv and not args.slurm:
        ap.error(f"unrecognized arguments: {' '.join(slurm_argv)}")
    try:
        study = load_study(args.study)
        if args.slurm:
            _check_slurm(slurm_argv)
    except GridError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out or ROOT / "runs" / "tune" / study.name
    out.mkdir(parents=True, exist_ok=True)
    if args.status:
        print(status(study))
        return 0
    if args.worker:
        return worker(study, out, slurm_argv if args.slurm else None)
    s = open_study(study, create=True)  # before the workers race to create it
    k = args.workers or study.workers
    cmd = [sys.executable, "-m", "experiments", "tune", str(args.study), "--out", str(out.resolve()), "--worker",
           *(["--slurm", *slurm_argv] if args.slurm else [])]
    procs = [subprocess.Popen(cmd, cwd=ROOT, preexec_fn=_die_with_parent) for _ in range(k)]
    codes = [p.wait() for p in procs]
    for code in codes:
        if code:  # its trial, if it died in one, was tried again by another worker (or is, by the next)
            print(f"a worker ended with {code}", file=sys.stderr)
    best = write_best(study, out)
    print(status(study))
    if best is not None:
        print(f"the best trial's config: {best} (deploy/local.sh --config {best})")
    return 0 if best is not None and _finished(s) >= study.trials else 1
