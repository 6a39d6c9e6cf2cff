"""What a learner adds to the run's experience: each transition into the shared buffer D (Algorithm 1,
line 11) and each episode's return to the chief (the best learner is chosen on them, section 3).

Transitions go in groups (proto Transitions: one message, one decode and one insert for up to GROUP_MAX
consecutive steps): a group goes once it is full, once its first transition is GROUP_S old (looked at
each step), and whenever the learner is about to wait (a period end, its t_stop, a stop). So a
transition reaches D at most GROUP_S and one time step later than it would alone, and never later than
the period end; the server then spends its per-message cost once per group.

Nothing sent is lost to a lapse or to a restart of the replay server: the learner keeps every
transition it sent after the last one the server's snapshot holds (the server's status says which:
ReplayStatus.durable), and after the server was gone it sends again those the server has not taken
(ReplayStatus.received) before anything new. The server drops what it already holds (the same
incarnation and a t not above the last it took).

What is kept goes into the learner's checkpoint too (`unsnapshotted`), so a whole run stopped hard
(power, a killed session) and resumed loses nothing: the resumed learner sends again, before its
first transition, what its predecessor had sent and the restored D lacks (`inherit`)."""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np
import zenoh

from learner.core import EpisodeBooks
from learner.stops import PeerLost, Stopped
from proto import Keys, RejectCounter, ReplayStatus, Transitions, events
from proto.rows import row_of
from proto.transport import BLOCK, PeerWatch
from proto.waiting import condition_pause, until

log = logging.getLogger("learner")

GROUP_MAX = 64
GROUP_S = 0.05
KEEP_MAX = 1 << 18
"""Transitions kept for sending again (Hopper: ~300 B each, 80 MB at most; the server's snapshot every
300 s acknowledges them long before that at this machine's speed)."""


class Experience:
    def __init__(self, session: zenoh.Session, keys: Keys, i: int, incarnation: str, run: str = ""):
        self.i = i
        self.incarnation = incarnation
        self.run = run
        self.server = PeerWatch(session, keys.alive("replay", 0))
        self._departures_seen = 0  # the server's departures this learner has sent again after
        self._transition = session.declare_publisher(keys.transitions(i), congestion_control=BLOCK)
        self._episode = session.declare_publisher(keys.episode(i), congestion_control=BLOCK)
        self.env_steps = 0  # steps this process has taken (a late joiner starts from the guide's t)
        self.transitions_sent = 0
        self.resent = 0
        self.books = EpisodeBooks(i)
        # Groups sent and not yet durable: (their last t, the payload, how many transitions).
        self.kept: collections.deque[tuple[int, bytes, int]] = collections.deque()
        self.kept_transitions = 0
        self._rows: list[np.ndarray] = []  # the group being gathered: D's rows of steps t0, t0 + 1, ...
        self._truncated: list[bool] = []
        self._t0 = 0
        self._since = 0.0  # when its first transition came
        self.forgotten = 0  # kept ones dropped at KEEP_MAX: what a crash of the server could lose
        # From the checkpoint this process went on from: (incarnation, [(last t, payload, transitions)]) to send again.
        self.inherited: list[tuple[str, list[tuple[int, bytes, int]]]] = []
        self._resumed = False  # went on from a checkpoint, and has not asked the server what it holds yet
        # A resumed process: the incarnation of this learner whose transitions D held last, and the last t
        # of it there, as the server said before this process sent anything. The chief counts that one's
        # steps up to there: also those taken after its last status, which it never heard of.
        self.predecessor: tuple[str, int] | None = None
        self._acks = threading.Condition()
        self._status: ReplayStatus | None = None
        self._statuses = 0
        self.rejects = RejectCounter(log)
        self._sub = session.declare_subscriber(keys.replay_status, self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        st = self.rejects.decode(ReplayStatus, sample.payload.to_bytes(), str(sample.key_expr))
        if st is not None:
            with self._acks:
                self._status = st
                self._statuses += 1
                self._acks.notify_all()

    def _acknowledged(self, st: ReplayStatus | None, field: str, incarnation: str | None = None) -> int:
        """The last t of this incarnation (or of `incarnation`) that the server reports in `field`
        ('received' or 'durable')."""
        if st is None or st.incarnations.get(str(self.i)) != (incarnation or self.incarnation):
            return -1
        return getattr(st, field).get(str(self.i), -1)

    def _trim(self) -> None:
        durable = self._acknowledged(self._status, "durable")
        while self.kept and self.kept[0][0] <= durable:
            self.kept_transitions -= self.kept.popleft()[2]

    def unsnapshotted(self) -> list[tuple[str, list[tuple[int, bytes, int]]]]:
        """For the checkpoint: per incarnation, (last t, payload, transitions) of the groups that no
        snapshot of D is known to hold: this process's kept ones and the one being gathered, and any
        inherited ones not sent again yet."""
        self._trim()
        mine = list(self.kept)
        if self._rows:
            mine.append((self._t0 + len(self._rows) - 1, self._group(), len(self._rows)))
        return [*self.inherited, (self.incarnation, mine)]

    def state_dict(self) -> dict:
        """For the checkpoint: the episode books and what no snapshot of D is known to hold."""
        return {"episodes": self.books.episodes, "last_reward": self.books.last_reward,
                "unsnapshotted": self.unsnapshotted()}

    def load_state_dict(self, state: dict) -> None:
        self.books.episodes, self.books.last_reward = state["episodes"], state["last_reward"]
        self.inherit(state["unsnapshotted"])

    def inherit(self, groups: list[tuple[str, list[tuple[int, bytes, int]]]]) -> None:
        """A resumed learner: what its predecessors kept, sent again before its first transition: per
        incarnation, (last t, the encoded group, its rows)."""
        self.inherited = [(inc, [(int(t), bytes(p), int(n)) for t, p, n in kept]) for inc, kept in groups if kept]
        self._resumed = True

    def ensure_server(self, t: int, timeout: float, stop: threading.Event) -> None:
        """Before transition t: while the replay server is away (restarting, or this link lapsed) wait for
        it, at most `timeout` s (a transition published with no server would be lost); once it is back,
        send again what it lost. Before the first one of a resumed learner: what it inherited."""
        if not (self.server.present and self.server.departures == self._departures_seen):
            if not self.server.present:
                log.warning("t = %d: the replay server of run %s is gone; waiting for it (at most %.0f s)", t,
                            self.run, timeout)
            if not self.server.wait(timeout, stop):
                if stop.is_set():
                    raise Stopped
                raise PeerLost(f"the replay server of run {self.run} has been gone for {timeout:.0f} s")
            self._departures_seen = self.server.departures
            log.info("t = %d: the replay server is back", t)
            self.resend(timeout, stop)
        if self._resumed:
            self.resend_inherited(timeout, stop)

    def catch_up(self, timeout: float, stop: threading.Event) -> None:
        """Between transitions (at a barrier, or done at t_stop with none left to send): a server that came
        back since the last one was sent gets now what it lacks, not at a next transition that may never
        come. Nothing while it is away: the next transition waits for it (`ensure_server`)."""
        if self.server.present and self.server.departures != self._departures_seen:
            self._departures_seen = self.server.departures
            log.info("the replay server is back")
            self.resend(timeout, stop)

    def _fresh_status(self, timeout: float, stop: threading.Event, kept: int) -> ReplayStatus | None:
        """A status the server sends after this call (so it reports what it holds now), or None after
        `timeout` s."""
        with self._acks:
            n0 = self._statuses
        fresh = lambda: self._statuses != n0  # noqa: E731
        if not until(fresh, timeout, stop, pause=condition_pause(self._acks, fresh)):
            log.warning("no status from the replay server%s", f": sending again all {kept} kept transitions"
                        if kept else "")
            return None
        return self._status

    def resend_inherited(self, timeout: float, stop: threading.Event) -> None:
        """Send again what the checkpoint's incarnations kept and the restored server lacks: those after
        the last t it took from that incarnation; all if it holds none of this learner's; none if it
        holds a later incarnation's (that one sent them again before its own, so D has them). Asked once,
        before this process's first transition, also with nothing to send: `predecessor` comes from it."""
        self._resumed = False
        st = self._fresh_status(timeout, stop, sum(n for _, kept in self.inherited for _, _, n in kept))
        holds = st.incarnations.get(str(self.i)) if st is not None else None
        if st is not None and holds is not None and holds != self.incarnation:
            self.predecessor = (holds, st.received.get(str(self.i), -1))
            log.info("D holds this learner's transitions up to t = %d of incarnation %s", self.predecessor[1], holds)
            events.emit("held", t=self.predecessor[1], incarnation=holds)
        for inc, kept in self.inherited:
            if holds is not None and holds != inc:
                log.info("not sending %d transitions of incarnation %s again: the server holds a later one's",
                         sum(n for _, _, n in kept), inc)
                continue
            received = self._acknowledged(st, "received", inc)  # -1 where it holds none of this learner's
            lacked = self._send_again(kept, received)
            log.info("sent again %d transitions of the checkpoint's incarnation %s the restored D lacks "
                     "(after t = %d)", lacked, inc, received)
            events.emit("sent_again", transitions=lacked, incarnation=inc, after=received, of="checkpoint")
        self.inherited = []

    def resend(self, timeout: float, stop: threading.Event) -> None:
        """After the server was gone: wait for a status from it as it is now, then send again, in order,
        what it has not taken. Nothing new is sent before, so the server sees each learner's t rising."""
        received = self._acknowledged(self._fresh_status(timeout, stop, self.kept_transitions), "received")
        lacked = self._send_again(self.kept, received)
        if lacked:
            log.info("sent again %d transitions the replay server had not taken (after t = %d)", lacked, received)
            events.emit("sent_again", transitions=lacked, incarnation=self.incarnation, after=received, of="lapse")

    def _send_again(self, kept, received: int) -> int:
        """The kept groups that end after t = `received`, in order; how many of their transitions the
        server lacks (it drops the rest of a group it holds in part)."""
        lacked = 0
        for t, payload, n in kept:
            if t > received:
                self._transition.put(payload)
                lacked += min(n, t - received)
        self.resent += lacked
        return lacked

    def store(self, t: int, obs: np.ndarray, env_action: np.ndarray, next_obs: np.ndarray, reward: float,
              terminated: bool, truncated: bool, send: bool = True) -> bool:
        """Transition t into the group being gathered, and the episode's books; True when the episode
        ended. The caller sends the group when `due` (ZenohStore). `send=False`: a stop came first, and
        the episode's return is not published either."""
        if self._rows and t != self._t0 + len(self._rows):
            raise ValueError(f"transition {t} does not follow {self._t0 + len(self._rows) - 1}: send the group first")
        if not self._rows:
            self._t0, self._since = t, time.monotonic()
        # D's row as the server stores it (replay/buffer.py); both flags travel: the TD target
        # bootstraps through a truncation (eq. 5).
        self._rows.append(row_of(obs, env_action, reward, next_obs, terminated))
        self._truncated.append(bool(truncated))
        self.env_steps += 1
        ended = self.books.add(t, reward, terminated or truncated)
        if ended is not None and send:
            self._episode.put(ended.encode())
        return ended is not None

    @property
    def due(self) -> bool:
        """The group being gathered should go now: it is full, or its first transition is GROUP_S old."""
        return len(self._rows) >= GROUP_MAX or (bool(self._rows) and time.monotonic() - self._since >= GROUP_S)

    @property
    def pending(self) -> int:
        return len(self._rows)

    @property
    def first_pending(self) -> int:
        return self._t0

    def _group(self) -> bytes:
        return Transitions(learner=self.i, t=self._t0, rows=np.stack(self._rows),
                           truncated=np.array(self._truncated, bool), incarnation=self.incarnation).encode()

    def send_group(self, send: bool = True) -> None:
        """The group gathered so far, published (`send`) or, when a stop came first, only kept for the
        checkpoint (the resumed learner sends it); in either case kept until the server calls it durable."""
        if not self._rows:
            return
        payload, n = self._group(), len(self._rows)
        if send:
            self._transition.put(payload)
            self.transitions_sent += n
        self._trim()
        self.kept.append((self._t0 + n - 1, payload, n))
        self.kept_transitions += n
        while self.kept_transitions > KEEP_MAX and len(self.kept) > 1:
            gone = self.kept.popleft()[2]
            self.kept_transitions -= gone
            self.forgotten += gone
        self._rows, self._truncated = [], []

    def close(self) -> None:
        self._sub.undeclare()
        self.server.undeclare()
