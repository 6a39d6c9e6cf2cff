"""The chief's status (every --status-period s) and its line per period on chief.out."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from proto import ChiefStatus, LearnerRow

if TYPE_CHECKING:
    from chief.core import ChiefCore
    from proto import RejectCounter


def chief_status(chief: ChiefCore, rejects: RejectCounter) -> ChiefStatus:
    """The chief's status message (proto/README.md, `chief_status`): the run and a row per learner."""
    live = chief.learners.live()
    rows = []
    for i, v in chief.learners.view.items():
        st = v.status
        rows.append(LearnerRow(
            learner=i, alive=i in live, t=v.t, env_steps=v.env_steps, last_reward=v.last_reward,
            mean_reward=v.mean_reward(), episodes=v.episodes, updates_per_s=st.updates_per_s if st else 0.0,
            last_eval=st.last_eval if st else None, phase=st.phase if st else "-"))
    p = chief.periods
    return ChiefStatus(period=p.period, t=max((v.t for v in chief.learners.view.values()), default=0),
                       env_steps=chief.learners.env_steps(), env_steps_budget=chief.cfg.env_steps, beta=p.beta,
                       best=chief.current_best(), learners=rows, d_best=p.d_best, d_change=p.d_change,
                       best_eval=chief.curve.best_eval(), elapsed_s=time.monotonic() - chief.started_at,
                       phase=chief.phase, rejected=dict(rejects.counts),
                       curve=list(chief.records.recent_curve), betas=list(chief.records.recent_betas),
                       t_stop=p.budget.t_stop if p.budget is not None else -1)


def period_line(row: dict, best_eval: float | None) -> str:
    """A periods.jsonl row as the chief's one line on chief.out (and local.sh's terminal)."""
    fmt = lambda x: "-" if x is None else f"{x:.4g}"  # noqa: E731
    means = row["mean_rewards"]
    return (f"period {row['period']:5d} t {row['t']:7d} env_steps {row['env_steps']:8d} beta {row['beta']:8.4g} "
            f"b {row['best']} D_best {fmt(row['d_best'])} D_change {fmt(row['d_change'])} "
            f"R {' '.join(fmt(means[i]) for i in sorted(means))} eval {fmt(best_eval)}")


def done_line(chief: ChiefCore) -> str:
    """The run's last line on chief.out: its steps against the budget, its time and the best learner."""
    total, secs = chief.learners.env_steps(), chief.run_seconds()
    return (f"done: {total} of {chief.cfg.env_steps} env steps in {secs:.1f} s "
            f"({1e4 * secs / max(total, 1):.2f} s per 10k env steps), best eval {chief.curve.best_eval()}, "
            f"best learner {chief.final_best}")
