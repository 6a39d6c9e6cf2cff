"""python -m experiments: run a grid of runs, resumably, and report on it.

    python -m experiments run experiments/hopper-100k.toml [--jobs J] [--out DIR]
    python -m experiments run GRID.toml --slurm [--jobs J] [--partition P --time T --nodes N ...]
    python -m experiments status GRID.toml [--out DIR]
    python -m experiments report [results/hopper-100k ...]
    python -m experiments pull RUN_FOLDER          (experiments/pull.py)
    python -m experiments audit [results/hopper-100k ...]   (experiments/audit.py)
    python -m experiments plan experiments/table1.toml      (experiments/plan.py)

`run` runs every run of the grid not yet complete (see experiments/runner.py) under
results/<grid name>/ (or --out); run it again to finish an interrupted grid. `report` rebuilds each
grid folder's plots and table from its CSVs alone (every results/*/ with a grid.toml by default).
`run --slurm` submits each run not yet complete, queued or running as a Slurm job of its own
(experiments/slurmgrid.py; every flag it does not know goes to ipe-slurm: docs/slurm.md ("Running on a Slurm
cluster")); `status` shows each run's state from squeue, sacct and the run folders. `pull` measures,
at an IPE-TD3 run's learner checkpoints, how hard eq. (6)'s IPE term pulls against its Q term.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.grid import GridError, load_grid

RESULTS = Path(__file__).resolve().parent.parent / "results"


def _folders(given: list[Path]) -> list[Path]:
    """The grid folders named, or every results/*/ with a grid.toml."""
    folders = given or sorted(p.parent for p in RESULTS.glob("*/grid.toml"))
    if not folders:
        raise GridError(f"no grid folder under {RESULTS} (a folder with a grid.toml)")
    return folders


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"a comma-separated list of seeds, not {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["pull"]:  # its own flags (experiments/pull.py)
        from experiments.pull import main as pull

        return pull(argv[1:])
    if argv[:1] == ["tune"]:  # its own flags (experiments/tune.py)
        from experiments.tune import main as tune

        return tune(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m experiments", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run every run of a grid that is not complete yet")
    run.add_argument("grid", help="the grid's TOML file")
    run.add_argument("--out", type=Path, help="the grid's folder (default results/<grid name>)")
    run.add_argument("--jobs", type=int, help="at most this many runs at once (default: the machine's cores; "
                     "runs start only while their learners' cores fit)")
    run.add_argument("--retries", type=int, default=1, help="start a failed run again this many times (default 1)")
    run.add_argument("--slurm", action="store_true", help="submit each run as a Slurm job (ipe-slurm) instead; "
                     "the flags this command does not know go to ipe-slurm (--partition, --time, --nodes, ...)")
    run.add_argument("--env-steps", type=int, help="a try of the grid: this budget for every run instead")
    run.add_argument("--seeds", type=_ints, help="a try of the grid: only these of its seeds (e.g. 0,1)")
    run.add_argument("--envs", type=lambda s: s.split(","), help="a try of the grid: only these of its envs")
    status = sub.add_parser("status", help="each run's state on Slurm: queued, running (with its ETA), complete, "
                            "failed (with its exit code and its log's tail)")
    status.add_argument("grid", help="the grid's TOML file")
    status.add_argument("--out", type=Path, help="the grid's folder (default results/<grid name>)")
    status.add_argument("--seeds", type=_ints, help="only these of its seeds (a try's)")
    status.add_argument("--envs", type=lambda s: s.split(","), help="only these of its envs (a try's)")
    sub.add_parser("pull", add_help=False, help="how hard eq. (6)'s IPE term pulls against its Q term, at an "
                   "IPE-TD3 run's checkpoints (python -m experiments pull --help)")
    sub.add_parser("tune", add_help=False, help="a hyperparameter search with Optuna over real runs, on "
                   "PostgreSQL or SQLite (python -m experiments tune --help)")
    pln = sub.add_parser("plan", help="what a grid costs at its budget and the seeds its comparisons need, "
                         "into <grid>-cost.md (experiments/plan.py)")
    pln.add_argument("grids", nargs="+", type=Path, help="grid files")
    aud = sub.add_parser("audit", help="each run's phi^init digest and D's count at the exit, into pairing.md")
    aud.add_argument("folders", nargs="*", type=Path, help="grid folders (default: every results/*/ with a grid.toml)")
    rep = sub.add_parser("report", help="plots and a Table-1 table from a grid folder's CSVs")
    rep.add_argument("folders", nargs="*", type=Path, help="grid folders (default: every results/*/ with a grid.toml)")
    args, slurm_argv = ap.parse_known_args(argv)
    if slurm_argv and not (args.command == "run" and args.slurm):
        ap.error(f"unrecognized arguments: {' '.join(slurm_argv)}")
    if args.command == "run" and args.out is None and (args.env_steps or args.seeds or args.envs):
        # its runs are named as the grid's: in the grid's folder they would stand for the real ones
        ap.error("a try of a grid (--env-steps, --seeds, --envs) needs --out DIR, a folder of its own")
    try:
        if args.command in ("run", "status") and (args.slurm if args.command == "run" else True):
            from experiments import slurmgrid

            grid = load_grid(args.grid).narrowed(getattr(args, "env_steps", None), args.seeds, args.envs)
            runner = slurmgrid.runner_for(grid, args.out or RESULTS / grid.name)
            runner.out.mkdir(parents=True, exist_ok=True)
            if args.command == "status":
                return slurmgrid.show(runner)
            from experiments.runner import check_flags

            check_flags(grid)
            (runner.out / "grid.toml").write_text(grid.source)
            return slurmgrid.submit_grid(runner, slurm_argv, args.jobs)
        if args.command == "run":
            if args.jobs is not None and args.jobs < 1:
                raise GridError("--jobs must be at least 1")
            if args.retries < 0:
                raise GridError("--retries must be >= 0")
            from experiments.runner import main_run

            grid = load_grid(args.grid).narrowed(args.env_steps, args.seeds, args.envs)
            return main_run(grid, args.out or RESULTS / grid.name, args.jobs, args.retries)
        if args.command in ("plan", "audit"):
            from experiments.audit import audit
            from experiments.plan import plan

            write = plan if args.command == "plan" else audit
            for path in args.grids if args.command == "plan" else _folders(args.folders):
                print(f"wrote {write(path)}")
            return 0
        from experiments.report import report

        for folder in _folders(args.folders):
            for path in report(folder):
                print(f"wrote {path}")
        return 0
    except GridError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
