"""The run's step accounting as a property (docs/design.md, "Accounting"): learners' `Steps` senders
(learner/steps.py) and the chief's accounting (chief/learners.py, chief/curve.py), driven by seeded random
schedules of steps, evaluations, checkpoints, kills, restarts from a checkpoint or afresh, chief
crashes and restores, and a network that delays, reorders, duplicates and loses messages: in order
from one publisher on one key (as Zenoh delivers them while a link holds), in any order across
publishers and keys, a lost message being one a lapse took, and what a killed process had sent
either delivered or lost before its token goes (Zenoh keeps nothing of a session that ended; a process
cut off but alive, which would speak again later, is fenced by its runner and is not in this model).
After every event the invariants hold:

- no step counted twice or invented: what the chief counts of each learner process is at most the
  steps that process took;
- the curve's x never goes back, across chief restores too, and no row counts steps not yet taken:
  a row's environment steps are at most those the run had taken by the row's time step;
- rows go out once each, in index order;

and once the network has delivered what it holds and every live learner's account is acknowledged:

- the chief counts every step of every live process, to the step, and knows which are done;
- every evaluation a live process published is on the curve, in its learner's column, unless the
  curve had gone past its index before that process began (a row does not wait for a learner that is
  gone).

The real sender and the real chief classes run; only the network, the clock and the chief's files
are this file's (a list of messages, a float, a list of rows).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import random

import pytest

from chief.curve import Curve
from chief.learners import Learners
from learner.steps import Account, StepsSender
from proto import EvalAck, EvalResult, Steps, StepsAck

SCHEDULES = 6000
EVAL_EVERY = 40  # time steps between a learner's evaluations
T_STOP = 400
STATUS_PERIOD = 0.5
STEP_S = 0.01  # the clock's advance per time step


class _Alive:
    def __init__(self) -> None:
        self.ids: set[int] = set()

    def snapshot(self) -> set[int]:
        return set(self.ids)


class _Rows:
    """The chief's curve.csv: rows survive a chief crash."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, int, dict[int, float]]] = []

    def curve_row(self, index: int, env_steps: int, returns: dict[int, float]) -> None:
        self.rows.append((index, env_steps, dict(returns)))


@dataclasses.dataclass
class Process:
    """One learner process: its real steps, and what its sender says of them."""

    learner: int
    name: str
    start: int  # the time step it began at
    t: int
    sender: StepsSender
    eval_index: int = 0
    first_index: int = 0  # the evaluations it takes itself are those after this index
    resumed: tuple[int, str, int] = (-1, "", -1)
    held: tuple[str, int] = ("", -1)
    steps: int = 0
    alive: bool = True
    unacked: dict[int, bytes] = dataclasses.field(default_factory=dict)  # as learner/evaluator.py keeps them
    checkpoint: tuple[int, int, dict, str, int] | None = None  # t, eval index, unacked, writer, its start

    @property
    def done(self) -> bool:
        return self.t >= T_STOP

    def account(self) -> Account:
        return Account(self.t, self.steps, self.steps, self.eval_index, self.first_index, self.done, *self.resumed,
                       *self.held, 0)


class World:
    def __init__(self, seed: int, n: int):
        self.rng = random.Random(seed)
        self.n = n
        self.clock = 0.0
        # In flight: one queue per publisher and key, (sender, kind) -> [(learner, payload)]; any queue's
        # head may go next.
        self.net: dict[tuple[str, type], collections.deque] = collections.defaultdict(collections.deque)
        self.procs: dict[int, list[Process]] = {i: [] for i in range(n)}
        self.alive = _Alive()
        self.rows = _Rows()
        self.saved: dict | None = None
        self.names = 0
        self.passed_before: dict[str, int] = {}  # per process: the curve's last row when it began
        self._chief(None)
        for i in range(n):
            self.spawn(i, fresh=True)

    # --- the chief --------------------------------------------------------------------------------
    def _chief(self, state: dict | None) -> None:
        self.learners = Learners(self.n, 10, self.alive)
        self.to_ack: list[tuple[int, int]] = []
        self.curve = Curve(self.learners, set(range(self.n)), self.rows)  # type: ignore[arg-type]
        if state is not None:  # as ChiefCore.load_state_dict
            self.learners.load_state_dict(state["learners"])
            self.curve.load_state_dict(state["curve"])
        self.curve.resume([[str(idx), str(x), str(max(ev.values()))] for idx, x, ev in self.rows.rows])
        self.curve_last = self.rows.rows[-1][1] if self.rows.rows else 0

    def save(self) -> None:
        """The chief's checkpoint (the parts of ChiefCore.state_dict that hold the accounting)."""
        self.saved = json.loads(json.dumps({"learners": self.learners.state_dict(), "curve": self.curve.state_dict()}))
        self.curve.unsaved = 0
        for i, index in self.to_ack:  # as the chief's save: every result taken is safe now
            self.send("chief", i, EvalAck, EvalAck(learner=i, index=index).encode())
        self.to_ack.clear()

    def chief_restored(self) -> None:
        """The chief crashes and comes back from its last checkpoint; what was on the wire to or from it
        is lost; every learner sees its token come back: its account and last results go again."""
        self.net.clear()
        self._chief(self.saved)
        for i in self.alive.ids:  # the restored chief sees their tokens come
            self.learners.view[i].awaiting_word = True
        for p in self.live():
            p.sender.unack()
            for _, payload in sorted(p.unacked.items()):  # as Evaluations.publish_again
                self.send(p.name, p.learner, EvalResult, payload)

    def send(self, sender: str, i: int, kind: type, payload: bytes) -> None:
        self.net[sender, kind].append((i, payload))

    def queues(self) -> list[tuple[str, type]]:
        return [q for q, m in self.net.items() if m]

    def deliver(self, q: tuple[str, type]) -> None:
        i, payload = self.net[q].popleft()
        self.take(i, q[1], payload)

    def take(self, i: int, kind: type, payload: bytes) -> None:
        if kind in (StepsAck, EvalAck):
            ack = kind.decode(payload)
            for p in self.live():
                if p.learner == i:
                    if kind is StepsAck:
                        p.sender.on_ack(ack)
                    else:
                        p.unacked.pop(ack.index, None)
            return
        if kind is Steps:
            msg = Steps.decode(payload)
            self.learners.steps(i, msg)
            ack = StepsAck(learner=i, incarnation=msg.incarnation, seq=msg.seq)
            self.send("chief", i, StepsAck, ack.encode())
        else:
            e = EvalResult.decode(payload)
            self.curve.add(i, e)
            self.to_ack.append((i, e.index))
        self.curve.write(before=self.save)
        if self.curve.unsaved:  # as the chief's loop: results held for later rows go into its checkpoint
            self.save()

    # --- the learners -----------------------------------------------------------------------------
    def live(self) -> list[Process]:
        return [p for ps in self.procs.values() for p in ps if p.alive]

    def spawn(self, i: int, fresh: bool) -> None:
        before = self.procs[i][-1] if self.procs[i] else None
        self.names += 1
        name = f"{i}.{self.names}"
        self.clock += 1.0  # a process starts a while after its predecessor's end
        put = lambda payload, i=i, name=name: self.send(name, i, Steps, payload)  # noqa: E731
        sender = StepsSender(put, i, name, STATUS_PERIOD, clock=lambda: self.clock, born=self.clock)
        if before is not None and before.checkpoint is not None and not fresh:
            t, index, unacked, writer, writer_start = before.checkpoint
            p = Process(i, name, t, t, sender, eval_index=index, first_index=t // EVAL_EVERY,
                        resumed=(t, writer, writer_start),
                        checkpoint=before.checkpoint)
            p.unacked.update(unacked)
            for _, payload in sorted(unacked.items()):  # Evaluations.resume: those not acknowledged at its checkpoint
                self.send(name, i, EvalResult, payload)
            # Before its first transition it asks the server how far D holds its predecessor's: some
            # t between the checkpoint and where that one was when it died.
            p.held = (before.name, self.rng.randint(t, before.t))
            run_t = max((q.t for q in self.live()), default=0)
            if run_t > t and self.rng.random() < 0.5:  # behind the run: it takes the run's clock
                p.t = p.start = run_t
                p.first_index = run_t // EVAL_EVERY
        else:  # a late joiner takes the run's clock: where the others are
            t = max((q.t for q in self.live()), default=0)
            p = Process(i, name, t, t, sender, eval_index=0, first_index=t // EVAL_EVERY)
        self.procs[i].append(p)
        self.passed_before[name] = max((idx for idx, _, _ in self.rows.rows), default=0)
        self.alive.ids.add(i)
        self.learners.view[i].awaiting_word = True  # as the chief's token callback
        sender.note(p.account())

    def step(self, p: Process, k: int) -> None:
        for _ in range(k):
            if p.done:
                break
            p.t += 1
            p.steps += 1
            self.clock += STEP_S
            if p.t % EVAL_EVERY == 0:
                p.eval_index = p.t // EVAL_EVERY
                payload = EvalResult(learner=p.learner, index=p.eval_index, t=p.t, env_steps=p.t,
                                     mean_return=float(p.t), returns=[float(p.t)]).encode()
                p.unacked[p.eval_index] = payload
                self.send(p.name, p.learner, EvalResult, payload)
            p.sender.note(p.account())
            p.sender.maybe()

    def kill(self, p: Process) -> None:
        """What it had sent reaches the chief before its token goes, or dies with it (each key's queue,
        either way): a dead process's word never comes after its token has gone."""
        p.alive = False
        for q in [q for q in self.queues() if q[0] == p.name]:
            if self.rng.random() < 0.5:
                self.net[q].clear()
            while self.net[q]:
                self.deliver(q)
        self.alive.ids.discard(p.learner)

    # --- the schedule -----------------------------------------------------------------------------
    def event(self, lossy: bool = True) -> str:
        r, live, queues = self.rng.random(), self.live(), self.queues()
        if r < 0.30 and live:
            p = self.rng.choice(live)
            self.step(p, self.rng.randint(1, 30))
            return f"step {p.name} to {p.t}"
        if r < 0.55 and queues:
            q = self.rng.choice(queues)
            self.deliver(q)
            return f"deliver {q[1].__name__} of {q[0]}"
        steps_queues = [q for q in queues if q[1] is not EvalResult]
        if r < 0.60 and steps_queues:
            q = self.rng.choice(steps_queues)
            self.net[q].appendleft(self.net[q][0])  # a resend crossing the acknowledgement
            return "duplicate"
        if r < 0.65 and steps_queues and lossy:
            q = self.rng.choice(steps_queues)
            self.net[q].popleft()  # lost in a lapse: the sender's resend is what brings it
            return "lose"
        if r < 0.72:
            self.clock += self.rng.uniform(0.1, 2.0)
            for p in live:
                p.sender.maybe()
            return "tick"
        if r < 0.77 and live:
            p = self.rng.choice(live)
            p.checkpoint = (p.t, p.eval_index, dict(p.unacked), p.name, p.start)
            return f"checkpoint {p.name} at {p.t}"
        if r < 0.81 and live and lossy:
            p = self.rng.choice(live)
            self.kill(p)
            return f"kill {p.name}"
        if r < 0.88:
            dead = [i for i in range(self.n) if i not in self.alive.ids]
            if dead:
                i = self.rng.choice(dead)
                self.spawn(i, fresh=self.rng.random() < 0.3)
                return f"restart {i}"
        if r < 0.92:
            self.save()
            return "chief save"
        if r < 0.95 and lossy:
            self.chief_restored()
            return "chief restored"
        return "nothing"

    def settle(self) -> None:
        """Nothing lost any more: deliver and tick until the network is empty and every account is
        acknowledged."""
        for _ in range(10_000):
            if queues := self.queues():
                self.deliver(self.rng.choice(queues))
                continue
            pending = [p for p in self.live() if p.sender.acked < p.sender.seq]
            if not pending:
                return
            self.clock += 1.5
            for p in pending:
                p.sender.maybe()
        raise AssertionError("the accounts never settled")

    # --- the invariants ---------------------------------------------------------------------------
    def taken_by(self, t: int) -> int:
        """Distinct environment steps the run had really taken by time step t: per learner, the time steps
        some process of it took (one resumed from a checkpoint takes some again: they count once)."""
        return sum(len({s for p in ps for s in range(p.start, min(t, p.t))}) for ps in self.procs.values())

    def check(self) -> None:
        for i, ps in self.procs.items():
            counted = self.learners.view[i].steps
            for p in ps:
                assert counted.get(p.name, 0) <= p.steps, f"{p.name}: counted {counted.get(p.name)} of {p.steps}"
        last = self.curve_last
        for idx, x, ev in self.rows.rows[self._checked_rows():]:
            assert x >= last, f"row {idx}: x {x} after {last}"
            t_row = max(int(r) for r in ev.values())  # the rows' returns are their t here
            assert x <= self.taken_by(t_row), f"row {idx}: x {x}, but {self.taken_by(t_row)} taken by t {t_row}"
            last = x
        self.curve_last = last
        idxs = [idx for idx, _, _ in self.rows.rows]
        assert idxs == sorted(set(idxs)), idxs

    def _checked_rows(self) -> int:
        n = getattr(self, "_n_checked", 0)
        self._n_checked = len(self.rows.rows)
        return n

    def check_settled(self) -> None:
        for p in self.live():
            v = self.learners.view[p.learner]
            assert v.steps.get(p.name) == p.steps, f"{p.name}: counted {v.steps.get(p.name)} of {p.steps}"
            assert v.newest == p.name and v.done == p.done, (p.name, v.newest, v.done, p.done)
        self.curve.write(final=True, before=self.save)
        self.check()
        on_curve = {(i, idx) for idx, _, ev in self.rows.rows for i in ev}
        for p in self.live():
            for idx in range(max(p.first_index, self.passed_before[p.name]) + 1, p.eval_index + 1):
                assert (p.learner, idx) in on_curve, f"{p.name}: evaluation {idx} is not on the curve"


def run_schedule(seed: int, events: int = 150) -> None:
    rng = random.Random(seed)
    world = World(seed, n=rng.randint(1, 3))
    trail: list[str] = []
    try:
        for _ in range(events):
            trail.append(world.event())
            world.check()
        for p in world.live():  # the end: every live process goes to its t_stop
            world.step(p, T_STOP)
        trail.append("to t_stop")
        world.settle()
        world.check_settled()
    except AssertionError as e:
        raise AssertionError(f"seed {seed}: {e}\nlast events: {trail[-12:]}") from e


@pytest.mark.parametrize("block", range(4))
def test_the_accounting_invariants_hold_over_random_schedules(block):
    for seed in range(block * SCHEDULES // 4, (block + 1) * SCHEDULES // 4):
        run_schedule(seed)


# --- each fix undone, the schedules find it --------------------------------------------------------

def _no_results_held_in_the_checkpoint(mp):
    mp.setattr(Curve, "state_dict", lambda self: {"held": []})


def _rows_ready_as_if(mp, attr: str, value) -> None:
    """Curve._row_ready judged with `attr` of every learner's view set to `value`."""
    orig = Curve._row_ready

    def ready(self, idx, live):
        kept = {i: getattr(v, attr) for i, v in self.learners.view.items()}
        for v in self.learners.view.values():
            setattr(v, attr, value)
        try:
            return orig(self, idx, live)
        finally:
            for i, k in kept.items():
                setattr(self.learners.view[i], attr, k)
    mp.setattr(Curve, "_row_ready", ready)


def _rows_do_not_wait_for_a_new_token_s_word(mp):
    _rows_ready_as_if(mp, "awaiting_word", False)


def _rows_do_not_wait_for_results_below_them(mp):
    orig = Curve._owed_by
    mp.setattr(Curve, "_owed_by", lambda self, i, below=None: 0 if below is not None else orig(self, i))


def _rows_do_not_wait_for_where_learners_are(mp):
    _rows_ready_as_if(mp, "t", 10**9)


def _no_checkpoint_before_rows(mp):
    orig = Curve.write
    mp.setattr(Curve, "write", lambda self, final=False, before=None: orig(self, final, None))


def _resume_point_credited_to_a_guess(mp):
    """As before the checkpoint named its writer: the one heard of that got furthest."""
    from chief.learners import LearnerView
    orig = LearnerView.resumed

    def resumed(self, inc, at, writer, writer_start):
        before = [x for x in self.starts if x != inc]
        guess = max(before, key=lambda x: self.starts[x] + self.steps[x]) if before else ""
        return orig(self, inc, at, guess, self.starts.get(guess, 0))
    mp.setattr(LearnerView, "resumed", resumed)


UNDONE = [_no_results_held_in_the_checkpoint, _rows_do_not_wait_for_a_new_token_s_word,
          _rows_do_not_wait_for_results_below_them, _rows_do_not_wait_for_where_learners_are,
          _no_checkpoint_before_rows, _resume_point_credited_to_a_guess]


@pytest.mark.parametrize("undo", UNDONE, ids=lambda f: f.__name__.strip("_"))
def test_the_schedules_find_each_fix_undone(monkeypatch, undo):
    """The property has teeth: with one fix of the accounting undone, some schedule of the quick loop's
    fails (a curve stepping back after a chief restore, a row counting steps jumped, a resume credited
    to the wrong process, results lost with a chief, rows going past a restarted learner)."""
    undo(monkeypatch)
    for seed in range(SCHEDULES):
        try:
            run_schedule(seed)
        except AssertionError:
            return
    raise AssertionError(f"no schedule of {SCHEDULES} finds {undo.__name__}")
