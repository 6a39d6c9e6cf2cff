"""Seconds per 10k environment steps of every --algo x --method, each run by deploy/local.sh to the
end of its budget with everything else at its defaults (td3 and sac on Hopper-v5, dqn on
CartPole-v1; N = 4, N = 1 for single). Writes bench/METHODS.md and bench/methods.json.

    .venv/bin/python -m bench.methods [--env-steps 10000] [--algos td3 sac dqn] [--methods ...]

The figure is the chief's: wall time from the run's start (all learners present) to the end of the
budget, per 10k environment steps summed over env copies; T_initial's update-free steps and the
evaluations are inside it, as in any run of that budget.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from bench.__main__ import machine
from bench.learner import ROOT, completed_run, steal_seconds
from chief.methods import METHODS
from proto.config import preset_values


@dataclass
class MethodsConfig:
    env_steps: int = 10_000
    """Budget of each run, in environment steps."""
    algos: tuple[str, ...] = ("td3", "sac", "dqn")
    methods: tuple[str, ...] = tuple(METHODS)
    learners: int = 4
    """N of every method whose presets do not fix it (single: 1)."""
    out: Path = ROOT / "bench" / "METHODS.md"


def main() -> int:
    cfg = tyro.cli(MethodsConfig, description=__doc__)
    rows = []
    t_all = time.monotonic()
    for algo in cfg.algos:
        for method in cfg.methods:
            n = int(preset_values(algo, method, None).get("learners", cfg.learners))
            st0, w0 = steal_seconds(), time.monotonic()
            r = completed_run(n, cfg.env_steps, env="CartPole-v1" if algo == "dqn" else "Hopper-v5",
                              extra=["--algo", algo, "--method", method])
            steal = (steal_seconds() - st0) / (time.monotonic() - w0)
            rows.append({"algo": algo, "method": method, "learners": n, **r, "steal_cores": steal})
            print(f"{algo} {method}: {r['s_per_10k']:.1f} s per 10k env steps "
                  f"(updates/s per learner {r['learner_updates_per_s']})", file=sys.stderr, flush=True)
    elapsed = time.monotonic() - t_all
    lines = [
        "# Seconds per 10k environment steps, every algorithm and method",
        "",
        f"`python -m bench.methods --env-steps {cfg.env_steps}`, {elapsed / 60:.1f} min. {machine()}",
        "",
        "Each run: `deploy/local.sh --algo A --method M --env-steps "
        f"{cfg.env_steps}` with every other flag at its default (td3 and sac: Hopper-v5; dqn: CartPole-v1; "
        f"N = {cfg.learners}, 1 for single), to the end of its budget. The figure is the chief's (its "
        "`done:` line): from the run's start to the end of the budget, per 10k environment steps, "
        "T_initial's update-free steps and the evaluations included. Updates/s: each learner's mean "
        "since its first update (drl: learner 0 updates, the actors do not).",
        "",
        "| algo | method | N | s per 10k env steps | run s | updates/s per learner | steal (cores) |",
        "|---|---|---:|---:|---:|---|---:|",
    ]
    for r in rows:
        ups = ", ".join(f"{u:.1f}" for u in r["learner_updates_per_s"])
        lines.append(f"| {r['algo']} | {r['method']} | {r['learners']} | {r['s_per_10k']:.1f} | {r['run_s']:.1f} | "
                     f"{ups} | {r['steal_cores']:.3f} |")
    lines += [
        "",
        "Reading it: the update is the whole cost. ipe, reload and eso do N updates per time step in "
        "each of N learners (Algorithm 1), N^2 per time step on this machine's cores; drl does N in "
        "one learner and single 1 per step, so per environment step they do N times fewer updates. "
        "Among ipe, reload and eso the differences are the period barrier (ipe waits at every "
        "M, reload at every M') and ipe's distance reports.",
    ]
    text = "\n".join(lines) + "\n"
    cfg.out.write_text(text)
    cfg.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
