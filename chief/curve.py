"""The learning curve (section 4.2): every learner's evaluation results, and the curve rows written as
soon as each evaluation instant is complete."""

from __future__ import annotations

import collections
from collections.abc import Callable

from chief.exports import Exports
from chief.learners import Learners
from chief.records import RunRecords
from proto import EvalResult


class Curve:
    def __init__(self, learners: Learners, evaluators: set[int], records: RunRecords, exports: Exports | None = None,
                 awaited: Callable[[], set[int]] = set):
        self.learners = learners
        # The learners a restored chief still waits for (Periods.awaiting_return): not live yet, but not
        # gone either. A row written without one would miss its results, and its own rows would come
        # after later ones.
        self.awaited = awaited
        self.exports = exports  # the run's policy files, from each row's evaluated policies
        self.evaluators = evaluators  # the learners whose policies are evaluated (drl: learner 0 only)
        self.records = records
        self.evals: dict[int, dict[int, EvalResult]] = collections.defaultdict(dict)
        self.written: set[int] = set()
        self._resumed_best: float | None = None

    def resume(self, rows: list[list[str]]) -> None:
        """A restored chief: the rows curve.csv already holds stay as written, and evaluations of those
        indices that come again (from learners restored to before them) are not written twice."""
        for row in rows:
            self.written.add(int(row[0]))
        if rows:
            self._resumed_best = float(rows[-1][2])

    def add(self, i: int, msg: EvalResult) -> None:
        self.evals[msg.index][i] = msg
        self.learners.view[i].evals[msg.index] = msg.mean_return

    def best_eval(self) -> float | None:
        """The latest evaluation instant's max over learners."""
        if not self.evals:
            return self._resumed_best
        return max(e.mean_return for e in self.evals[max(self.evals)].values())

    def _held(self, i: int) -> set[int]:
        """The indices whose result from learner i this chief holds (since its start)."""
        return {idx for idx, ev in self.evals.items() if i in ev}

    def _got(self, i: int) -> set[int]:
        """The indices whose result from learner i this chief can still write or has written: the rows it
        wrote (a restored chief's too) and the results it holds."""
        return self.written | self._held(i)

    def _owed_by(self, i: int) -> int:
        """Results of learner i its status announces (every index up to its newest published one, from the
        first the chief heard of) that this chief does not hold."""
        v = self.learners.view[i]
        last = v.status.eval_index if v.status is not None else 0
        got = self._got(i)
        if last <= 0 or last in got:
            return 0
        first = min([k for k in v.evals if k <= last] or [last])
        return last - first + 1 - sum(1 for k in got if first <= k <= last)

    def owed(self) -> int:
        """Evaluation results the learners' statuses say they published that have not arrived yet.

        Indices, not counts: a restored learner sends its last results again and counts only what it
        evaluates itself, and a restored chief holds only what came after its restart."""
        return sum(self._owed_by(i) for i in self.learners.view)

    def _row_ready(self, idx: int, live: set[int]) -> bool:
        """Every evaluating learner has published evaluation idx, gone past it, or cannot publish it:
        gone, or done with every evaluation its status announced delivered; and every live learner has
        said how far it is (a chief restored from the run's start knows none yet: a row's environment
        steps would count from 0), up to its evaluation's time step (or the row's) unless it is done: a
        learner restarted from a checkpoint far behind the run takes the run's clock from a guide, and
        until its status after that jump is in, the row would count the steps it jumped as taken."""
        ev = self.evals[idx]
        t_row = min((e.t for e in ev.values()), default=0)
        for i in live:
            v = self.learners.view.get(i)
            if v is not None and (v.status is None or (not v.done and v.t < (ev[i].t if i in ev else t_row))):
                return False
        for i in self.evaluators:
            if i in ev or i not in live:
                continue
            got = self._held(i)
            if got and max(got) > idx:  # results go out in index order: idx will not come from i
                continue
            v = self.learners.view[i]
            if not v.done or self._owed_by(i):
                return False
        return True

    def write(self, final: bool = False, before: Callable[[], None] | None = None) -> None:
        """Append the rows that are complete (all rows when `final`), in index order.

        A row's environment steps are those the run had actually taken at the evaluation's time step:
        the sum over learners and their incarnations (Learners.steps_at), so after a learner dies or
        joins late the x-axis still counts real interactions, not N t.

        `before`: called once before the first row goes out (the chief saves its checkpoint there), so
        that a chief restored later knows every incarnation these rows counted and its next row cannot
        count fewer steps than they do.
        """
        live = self.learners.live() | self.awaited()
        for idx in sorted(set(self.evals) - self.written):
            if not final and not self._row_ready(idx, live):
                return
            if before is not None:
                before()
                before = None
            ev = self.evals[idx]
            steps = self.learners.steps_at(max(e.t for e in ev.values()))
            self.records.curve_row(idx, steps, {i: e.mean_return for i, e in ev.items()})
            self.written.add(idx)
            if self.exports is not None:
                self.exports.row(ev, steps)
