"""What the chief knows of its learners: who is alive and running, their episodic rewards (for the
best learner, section 3), their statuses, and the environment steps each has taken."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from chief.logic import committed_steps, select_best
from proto import DistanceReport, EpisodeReward, LearnerStatus, Steps


@dataclass
class LearnerView:
    """What the chief knows of one learner."""

    recent: collections.deque
    episodes: int = 0
    last_reward: float | None = None
    status: LearnerStatus | None = None  # for the watcher only: nothing below reads it
    # Per incarnation: its newest Steps (the highest seq): the accounting is these alone.
    accounts: dict[str, Steps] = field(default_factory=dict)
    # Per process incarnation (a learner restarted with the same id is a new one): steps and transitions.
    steps: dict[str, int] = field(default_factory=dict)
    sent: dict[str, int] = field(default_factory=dict)
    # Per incarnation: the time step its count of steps began at, t - env_steps as last heard (0, a late
    # joiner's t, and later again if it took the run's clock from a guide: docs/design.md, "Liveliness and lapses").
    starts: dict[str, int] = field(default_factory=dict)
    credited: set[str] = field(default_factory=set)  # incarnations whose resume point was counted
    # Per incarnation: how many of its transitions D owes, once a later incarnation went on from a
    # checkpoint at `at`: all before `at` (they are in the buffer's snapshot or in that checkpoint, which
    # sends them again), none from `at` on (they are taken again, and may have died with a buffer killed
    # at the same time: docs/design.md, "Nothing lost at the buffer").
    caps: dict[str, int] = field(default_factory=dict)
    t: int = 0  # the newest incarnation's time step, as last heard
    ever_alive: bool = False
    # Its token came and no word of the process that holds it yet: that may be one the chief has not
    # heard of (a restarted learner), behind where the newest it knows was (Curve waits for its word).
    awaiting_word: bool = False
    evals: dict[int, float] = field(default_factory=dict)

    @property
    def env_steps(self) -> int:
        """Its distinct time steps: each counted once, however many of its incarnations took it (one
        resumed from a checkpoint takes again the steps its predecessor took after it)."""
        return self.covered(self.steps)

    def covered(self, counts: dict[str, int], t: int | None = None, running: str | None = None) -> int:
        """The time steps some incarnation took, each once: incarnation inc took [start, start + counts[inc])
        (`starts`); up to time step t if given, where the `running` one has taken every step to t."""
        spans = []
        for inc, start in self.starts.items():
            end = start + counts.get(inc, 0)
            if t is not None:
                end = t if inc == running else min(end, t)
            if end > start:
                spans.append((start, end))
        # One heard of only by its count (a report before any Steps) has no start yet: its steps add.
        total, reach = sum(n for inc, n in counts.items() if inc not in self.starts), 0
        for a, b in sorted(spans):
            if b > reach:
                total += b - max(a, reach)
                reach = b
        return total

    @property
    def account(self) -> Steps | None:
        """The newest incarnation's newest Steps (None before any came)."""
        return self.accounts.get(self.newest) if self.newest is not None else None

    @property
    def done(self) -> bool:
        a = self.account
        return a is not None and a.done

    @property
    def eval_index(self) -> int:
        a = self.account
        return a.eval_index if a is not None else 0

    @property
    def eval_from(self) -> int:
        a = self.account
        return a.eval_from if a is not None else 0

    def apply(self, msg: Steps) -> bool:
        """Take one Steps; False (and nothing changed) for one of a seq already taken: a duplicate, or
        one overtaken by a later one of the same incarnation."""
        old = self.accounts.get(msg.incarnation)
        if old is not None and msg.seq <= old.seq:
            return False
        self.accounts[msg.incarnation] = msg
        if msg.incarnation == self.newest:
            self.awaiting_word = False
        self.count(msg.incarnation, msg.env_steps, msg.t)
        if msg.resumed_at >= 0:
            self.resumed(msg.incarnation, msg.resumed_at, msg.resumed_from, msg.resumed_from_start)
        if msg.held_t >= 0:
            self.held(msg.held_incarnation, msg.held_t)
        self.sent[msg.incarnation] = max(self.sent.get(msg.incarnation, 0), msg.transitions_sent)
        return True

    def count(self, incarnation: str, env_steps: int, t: int) -> None:
        if env_steps >= self.steps.get(incarnation, 0):  # the newest word of it (statuses can cross reports)
            self.steps[incarnation] = env_steps
            self.starts[incarnation] = t - env_steps
            # t is where the newest incarnation (the last one heard of) is: one resumed from a checkpoint
            # is behind its dead predecessor's last word, and t_stop is spread from where it is.
            if incarnation == self.newest:
                self.t = t

    @property
    def newest(self) -> str | None:
        """The process of this learner that runs now, if any does: of those whose Steps came, the one born
        last (a first word of a dead one can come after its successor's, across a lapse); the first heard
        of wins a tie. Before any Steps, the incarnation heard of last (in a report)."""
        if not self.accounts:
            return next(reversed(self.starts), None)
        return max(enumerate(self.accounts.values()), key=lambda ia: (ia[1].born, ia[0]))[1].incarnation

    def resumed(self, incarnation: str, at: int, writer: str, writer_start: int) -> None:
        """Incarnation went on from the checkpoint at time step `at` that `writer` wrote, which began taking
        steps at `writer_start`: the writer took every step from there to `at`, also those the chief never
        heard of (after its last word, or all of them: a restored chief may never have heard of it), counted
        once."""
        if incarnation in self.credited:
            return
        self.credited.add(incarnation)
        if not writer or writer == incarnation:
            return
        if writer not in self.starts:  # before every one heard of: `newest` is the last one
            self.starts = {writer: writer_start, **self.starts}
            self.steps.setdefault(writer, 0)
        self._took_up_to(writer, at)
        before = [inc for inc in self.starts if inc != incarnation]
        for inc in before:
            # D owes none of its steps from `at` on. The checkpoint's incarnation owes those before it
            # (what it had not sent is in the checkpoint, which the successor sends); one that died before
            # that one began (killed before its first checkpoint) owes what it sent, not what it took:
            # the steps of its group being gathered died with it.
            owed = self.steps[inc] if inc == writer else min(self.steps[inc], self.sent.get(inc, 0))
            cap = max(0, min(at - self.starts[inc], owed))
            self.caps[inc] = min(self.caps.get(inc, cap), cap)

    def _took_up_to(self, incarnation: str, t: int) -> None:
        """Incarnation took every time step up to t: its count reaches t where it was short of it."""
        self.steps[incarnation] = max(self.steps[incarnation], t - self.starts[incarnation])

    def held(self, incarnation: str, t: int) -> None:
        """D held incarnation's transitions up to time step t when a successor resumed (the server told
        the successor, before it sent any): its steps up to t were taken, also those after its last word
        to the chief, and D owes them."""
        if incarnation not in self.starts:
            return
        self._took_up_to(incarnation, t)
        if incarnation in self.caps:
            self.caps[incarnation] = max(self.caps[incarnation], t - self.starts[incarnation])

    def frontier(self) -> int:
        """The time step from which the newest incarnation's steps are new: its t, or past it the end of
        the steps its predecessors took that it is taking again (one resumed from an older checkpoint)."""
        spans = sorted((s, s + self.steps.get(inc, 0)) for inc, s in self.starts.items())
        reach = self.t
        for a, b in spans:
            if a <= reach < b:
                reach = b
        return reach

    def steps_at(self, t: int, running: str | None) -> int:
        """Distinct environment steps this learner had taken by time step t, over all its incarnations:
        one a time step from its start; an incarnation that is over (dead, done) stops at its last count.
        `running`: the incarnation still taking steps, if any."""
        return self.covered(self.steps, t, running)

    def promised(self) -> int:
        """The transitions D must hold from this learner: what each incarnation sent, or, where a later
        one went on from a checkpoint, its time steps before that checkpoint (see `caps`)."""
        return sum(self.caps.get(inc, self.sent.get(inc, 0)) for inc in self.sent.keys() | self.caps.keys())

    def mean_reward(self) -> float | None:
        return sum(self.recent) / len(self.recent) if self.recent else None

    def state_dict(self) -> dict:
        return {"recent": list(self.recent), "episodes": self.episodes, "last_reward": self.last_reward,
                "steps": self.steps, "sent": self.sent, "starts": self.starts, "credited": sorted(self.credited),
                "caps": self.caps,
                "t": self.t, "ever_alive": self.ever_alive, "evals": {str(k): r for k, r in self.evals.items()},
                "status": self.status.encode().hex() if self.status is not None else None,
                "accounts": {inc: a.encode().hex() for inc, a in self.accounts.items()}}

    def load_state_dict(self, s: dict) -> None:
        self.recent.extend(s["recent"])
        self.episodes, self.last_reward = s["episodes"], s["last_reward"]
        self.t, self.ever_alive = s["t"], s["ever_alive"]
        self.steps, self.sent, self.starts = dict(s["steps"]), dict(s["sent"]), dict(s["starts"])
        self.credited = set(s["credited"])
        # What D owes of incarnations a successor went on from: `resumed` sets it once (credited), so a
        # restored chief that lost it would count their steps taken twice as owed.
        self.caps = dict(s["caps"])
        self.evals = {int(k): r for k, r in s["evals"].items()}
        self.status = LearnerStatus.decode(bytes.fromhex(s["status"])) if s["status"] else None
        self.accounts = {inc: Steps.decode(bytes.fromhex(h)) for inc, h in s["accounts"].items()}


class Learners:
    def __init__(self, n: int, recent_episodes: int, alive):
        """`alive`: the live ids (`snapshot()`, `refresh()`, `undeclare()`; proto/transport.py AliveSet)."""
        self.n = n
        self.recent_episodes = recent_episodes
        self.view = {i: LearnerView(recent=collections.deque(maxlen=recent_episodes)) for i in range(n)}
        self.alive = alive

    def live(self) -> set[int]:
        return self.alive.snapshot()

    def running(self) -> set[int]:
        """Live learners that have not reached the end of their budget."""
        return {i for i in self.live() if not self.view[i].done}

    def ever_ran(self) -> bool:
        return any(v.ever_alive for v in self.view.values())

    def any_done(self) -> bool:
        return any(v.done for v in self.view.values())

    # --- ingest (on the chief's thread) ------------------------------------------------------------
    def episode(self, i: int, msg: EpisodeReward) -> None:
        v = self.view[i]
        v.recent.append(msg.reward)
        v.episodes += 1
        v.last_reward = msg.reward

    def status(self, i: int, msg: LearnerStatus) -> None:
        """What the watcher shows of learner i (the chief's status); no count reads it."""
        self.view[i].status = msg

    def steps(self, i: int, msg: Steps) -> bool:
        """Learner i's step accounting (LearnerView.apply); the chief acknowledges msg.seq either way."""
        return self.view[i].apply(msg)

    # --- environment steps -------------------------------------------------------------------------
    def env_steps(self) -> int:
        return sum(v.env_steps for v in self.view.values())

    def transitions_promised(self) -> int:
        """What the replay server must hold at the end (its exit message): LearnerView.promised, summed."""
        return sum(v.promised() for v in self.view.values())

    def promised_by(self) -> dict[str, int]:
        """transitions_promised per "learner/incarnation" (the end event, beside the server's `taken`)."""
        return {f"{i}/{inc}": v.caps.get(inc, v.sent.get(inc, 0)) for i, v in self.view.items()
                for inc in v.sent.keys() | v.caps.keys()}

    def steps_at_period_end(self, period_reports: dict[int, DistanceReport], running: set[int]) -> int:
        at_report = {i: self.view[i].covered({**self.view[i].steps, r.incarnation: r.env_steps})
                     for i, r in period_reports.items()}
        return committed_steps({i: v.env_steps for i, v in self.view.items()}, at_report, running)

    def steps_at(self, t: int, live: set[int] | None = None) -> int:
        """The run's environment steps at time step t: the sum over learners (LearnerView.steps_at).
        `live`: who is live, as the caller judged it (a token can come between its look and this one)."""
        live = self.live() if live is None else live
        return sum(v.steps_at(t, self._running(i, live)) for i, v in self.view.items())

    def _running(self, i: int, live: set[int]) -> str | None:
        """Learner i's incarnation that is taking steps now, if any: its newest, while it is live and not done."""
        v = self.view[i]
        return v.newest if i in live and v.account is not None and not v.done else None

    def counted_at(self, t: int, live: set[int]) -> dict[str, dict[str, list]]:
        """What steps_at(t, live) adds up: per learner, per incarnation, [its start, its steps, running]."""
        return {str(i): {inc: [s, v.steps[inc], inc == self._running(i, live)] for inc, s in v.starts.items()}
                for i, v in self.view.items()}

    # --- the best learner (section 3) --------------------------------------------------------------
    def best_of(self, candidates: set[int], fallback: int) -> int:
        """b = argmax over `candidates` of the mean of the last E_r episodic rewards (chief.logic)."""
        return select_best({i: self.view[i].recent for i in candidates}, candidates, self.recent_episodes, fallback)

    def state_dict(self) -> dict:
        return {str(i): v.state_dict() for i, v in self.view.items()}

    def load_state_dict(self, state: dict) -> None:
        for key, s in state.items():
            self.view[int(key)].load_state_dict(s)

    def close(self) -> None:
        self.alive.undeclare()
