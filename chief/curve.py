"""The learning curve (section 4.2): every learner's evaluation results, and the curve rows written as
soon as each evaluation instant is complete."""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable

from chief.exports import Exports
from chief.learners import Learners
from chief.records import RunRecords
from proto import EvalResult, events

log = logging.getLogger("chief")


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
        self.unsaved = 0  # results taken since the chief's last checkpoint (which keeps those not written)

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
        self.unsaved += 1

    def state_dict(self) -> dict:
        """The results held for rows not written yet: a chief restored without them would skip their
        rows (a learner sends only its last few again, and a row can wait long on a slow learner)."""
        return {"held": [e.encode().hex() for idx, ev in sorted(self.evals.items()) if idx not in self.written
                         for e in ev.values()]}

    def load_state_dict(self, state: dict) -> None:
        for h in state["held"]:
            e = EvalResult.decode(bytes.fromhex(h))
            self.add(e.learner, e)
        self.unsaved = 0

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

    def _owed_by(self, i: int, below: int | None = None) -> int:
        """Results of learner i its Steps announce that this chief does not hold: those its process
        publishes (after `eval_from`) up to its newest published one (and below `below`)."""
        v = self.learners.view[i]
        last = v.eval_index if below is None else min(v.eval_index, below - 1)
        first = v.eval_from + 1
        if last < first:
            return 0
        got = self._got(i)
        return last - first + 1 - sum(1 for k in got if first <= k <= last)

    def owed(self) -> int:
        """Evaluation results the learners' Steps say they published that have not arrived yet.

        Indices, not counts: a restored learner sends its last results again and counts only what it
        evaluates itself, and a restored chief holds only what came after its restart."""
        return sum(self._owed_by(i) for i in self.learners.view)

    def _row_ready(self, idx: int, live: set[int]) -> bool:
        """Every evaluating learner has published evaluation idx or cannot publish it: gone, its process
        begun after idx's time step (a late joiner, or one resumed past it), or done with every evaluation
        its Steps announced delivered (a process that passed idx's time step publishes it, in order after
        the ones before, and a successor resumed from an older checkpoint publishes it again, so holding a
        later index of the learner says nothing of this one); and every live learner has
        said how far it is (a chief restored from the run's start knows none yet: a row's environment
        steps would count from 0), up to its evaluation's time step (or the row's) unless it is done: a
        learner restarted from a checkpoint far behind the run takes the run's clock from a guide, and
        until its Steps after that jump are in, the row would count the steps it jumped as taken."""
        ev = self.evals[idx]
        t_row = min((e.t for e in ev.values()), default=0)
        for i in live:
            v = self.learners.view.get(i)
            if v is not None and (v.account is None or v.awaiting_word
                                  or (not v.done and v.t < (ev[i].t if i in ev else t_row))):
                return False
        for i in self.evaluators:
            if i in live and self._owed_by(i, below=idx):  # a row waits for the results before it
                return False
            if i in ev or i not in live:
                continue
            v = self.learners.view[i]
            if v.newest is not None and v.starts.get(v.newest, -1) >= t_row:
                continue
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
        alive = self.learners.live()  # one look for the whole write: a token can come meanwhile
        live = alive | self.awaited()
        if not live and not final:
            return  # no learner to wait for: results of those gone come in any order; the rows wait
        top = max(self.written, default=0)
        for idx in sorted(set(self.evals) - self.written):
            if idx < top:  # later rows went out while its learners were gone: its place has passed
                log.warning("evaluation %d came after row %d was written: left off the curve", idx, top)
                del self.evals[idx]
                continue
            if not final and not self._row_ready(idx, live):
                return
            if before is not None:
                before()
                before = None
            ev = self.evals[idx]
            t = max(e.t for e in ev.values())
            steps = self.learners.steps_at(t, alive)  # who was live as the row was judged ready
            self.records.curve_row(idx, steps, {i: e.mean_return for i, e in ev.items()})
            # What the row's x counted, per learner and incarnation ([start, steps, running]): a curve
            # that steps back can be read off the events.
            events.emit("row", index=idx, t=t, env_steps=steps, live=sorted(live), results=sorted(ev),
                        counted=self.learners.counted_at(t, alive))
            self.written.add(idx)
            if self.exports is not None:
                self.exports.row(ev, steps)
