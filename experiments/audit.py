"""python -m experiments audit [results/GRID ...]: what a reader checks a grid's pairing and loss claims by,
from the committed run folders alone, into `<grid folder>/pairing.md`.

Per run: its φ^init digest recomputed from its config.json by this checkout's code (the policy learner 0
starts from: every learner of a run starts from the same one, Algorithm 1 line 1), the digest the run
logged itself where it did (complete.json's `phi_init`, kept from the learners' logs by the runner), and
what its replay server counted at the exit (complete.json's `replay_summary`; end.json's promised and
held transitions). Runs of one seed pair when their digests are equal.
"""

from __future__ import annotations

from pathlib import Path

from experiments.grid import load_grid, marker_of
from proto.runinfo import run_end


def phi_init(config: Path) -> str:
    """The digest of learner 0's initial policy for the run `config` describes, as a learner builds it."""
    import torch

    from learner.core import Parts
    from learner.nets import numpy_params
    from proto import LearnerConfig, params_digest
    from proto.runtime import parse

    cfg = parse(LearnerConfig, "audit", ["--config", str(config), "--id", "0", "--device", "cpu"])
    parts = Parts.build(cfg, torch.device("cpu"))
    try:
        return params_digest(numpy_params(parts.algo))
    finally:
        parts.env.close()
        parts.eval_env.close()


def audit(folder: Path) -> Path:
    grid = load_grid(folder / "grid.toml")
    lines = ["# Pairing and loss checks", "",
             "Per run: φ^init, the digest of the policy every learner of the run starts from, recomputed from "
             "its config.json by `python -m experiments audit` (learner/core.py builds it from the run seed "
             "alone); the digest the run logged itself, where it did (runs from 305ab78 on); what the replay "
             "server counted at the exit, where its log was kept (complete.json), and the promised and held "
             "transitions of end.json where the run's commit wrote one. Runs of one seed are paired when "
             "their φ^init digests are equal. \"-\": not recorded by the run's commit.", "",
             "| seed | run | φ^init (recomputed) | φ^init (logged) | replay server at the exit "
             "| end.json: promised / held |",
             "|---:|---|---|---|---|---|"]
    by_seed: dict[int, set[str]] = {}
    for spec in sorted(grid.runs(), key=lambda s: (s.seed, s.name)):
        run = folder / "runs" / spec.name
        if marker_of(run) is None or not (run / "config.json").is_file():
            continue
        marker = marker_of(run) or {}
        digest = phi_init(run / "config.json")
        by_seed.setdefault(spec.seed, set()).add(digest)
        logged = sorted({d for ds in (marker.get("phi_init") or {}).values() for d in ds})
        summary = "; ".join(marker.get("replay_summary") or []) or "-"
        end = run_end(run)
        held = (f"{end['transitions_promised']:,} / {end['transitions_held']:,}"
                if end.get("transitions_held") is not None else "-")
        lines.append(f"| {spec.seed} | {spec.name} | `{digest}` | {', '.join(f'`{d}`' for d in logged) or '-'} "
                     f"| {summary} | {held} |")
    split = sorted(s for s, ds in by_seed.items() if len(ds) > 1)
    lines += ["", "Every seed's runs share one φ^init." if not split
              else f"Seeds whose runs do not share one φ^init: {', '.join(map(str, split))}."]
    out = folder / "pairing.md"
    out.write_text("\n".join(lines) + "\n")
    return out



__all__ = ["audit", "phi_init"]
