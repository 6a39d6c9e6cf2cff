"""Before/after figures for bench/NOTES.md: this checkout against another one, side by side.

    git worktree add /tmp/before <commit> && (cd /tmp/before && deploy/setup.sh)
    .venv/bin/python -m bench.compare --before /tmp/before

Each repetition runs every variant once, one after the other, so that a ratio compares
measurements taken minutes apart on the same machine; medians over the repetitions. The variants:
the tight loop of each checkout; one learner in the running system (N = 1, 1 and 4 updates per
time step) for each checkout and for this one with each of --variants' flags; and the
default job (Hopper-v5, N = 4) run to the end of a --default-steps budget by each checkout.
"""

from __future__ import annotations

import json
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from bench.learner import PY, ROOT, completed_run, system_run, tight_loop


@dataclass
class CompareConfig:
    before: Path
    """A checkout of the earlier commit, set up (its own .venv)."""
    reps: int = 3
    """Repetitions of the tight-loop and system variants."""
    seconds: float = 15.0
    """Measuring window of each variant."""
    default_steps: int = 10_000
    """Budget of the default-job runs (0: skip them)."""
    default_reps: int = 1
    """Default-job runs per checkout."""
    variants: tuple[str, ...] = ()
    """Extra runs of this checkout with these flags, e.g. --variants "--eval-inline"."""
    out: Path = ROOT / "bench" / "COMPARE.md"


def main() -> int:
    cfg = tyro.cli(CompareConfig, description=__doc__)
    before_py = str(cfg.before / ".venv" / "bin" / "python")
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    sides = {"before": (cfg.before, before_py), "after": (ROOT, PY)}
    res: dict[str, list] = {}

    def add(name: str, value: float) -> None:
        res.setdefault(name, []).append(value)
        log(f"{name}: {value:.2f}")

    for rep in range(cfg.reps):
        log(f"repetition {rep + 1} of {cfg.reps}")
        for side, (root, py) in sides.items():
            tight = tight_loop("Hopper-v5", cfg.seconds, False, root=root, python=py)
            add(f"tight loop, {side}", tight["updates_per_s"])
        for u in (1, 4):
            extra = ["--updates-per-step", str(u)]
            for side, (root, _) in sides.items():
                add(f"system N=1 U={u}, {side}", system_run(1, cfg.seconds, extra=extra, root=root)["updates_per_s"])
            for flags in cfg.variants:
                add(f"system N=1 U={u}, after {flags}",
                    system_run(1, cfg.seconds, extra=[*extra, *flags.split()])["updates_per_s"])
    for _ in range(cfg.default_reps if cfg.default_steps else 0):
        for side, (root, _) in sides.items():
            r = completed_run(4, cfg.default_steps, root=root)
            add(f"default job s/10k env steps, {side}", r["s_per_10k"])
            add(f"default job updates/s per learner, {side}", statistics.median(r["learner_updates_per_s"]))
    lines = ["| measurement | runs | median |", "|---|---|---:|"]
    for name, xs in res.items():
        lines.append(f"| {name} | {', '.join(f'{x:.1f}' for x in xs)} | {statistics.median(xs):.1f} |")
    md = "\n".join(lines) + "\n"
    print(md)
    cfg.out.write_text(f"# bench.compare: before = {cfg.before}\n\n" + md)
    cfg.out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
