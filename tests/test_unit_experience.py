"""learner.experience.Experience's books of what it sent: it keeps what the replay server's last snapshot
does not hold, and after the server was gone sends again, in order, what the server has not taken."""

from __future__ import annotations

import collections
import threading
from types import SimpleNamespace

import numpy as np

from learner.core import EpisodeBooks
from learner.experience import Experience
from proto import ReplayStatus, Transition


class Pub:
    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _experience() -> tuple[Experience, Pub]:
    e = Experience.__new__(Experience)  # without a Zenoh session: the publishers are recorders
    pub = Pub()
    e.i, e.incarnation = 1, "me"
    e._transition, e._episode = pub, Pub()
    e.env_steps = e.transitions_sent = e.resent = e.forgotten = 0
    e.books = EpisodeBooks(1)
    e.kept = collections.deque()
    e.inherited = []
    e._acks, e._status, e._statuses = threading.Condition(), None, 0
    return e, pub


def _status(e: Experience, received: int, durable: int, incarnation: str = "me") -> None:
    st = ReplayStatus(size=0, capacity=1, inserts=0, sample_requests=0, batches_served=0, insert_rate=0.0,
                      sample_rate=0.0, received={"1": received}, durable={"1": durable},
                      incarnations={"1": incarnation})
    e.rejects = SimpleNamespace(decode=lambda cls, payload, key: st)
    e._on_status(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b""), key_expr="k"))


def _store(e: Experience, t: int) -> None:
    z = np.zeros(2, np.float32)
    e.store(t, z, z[:1], z, 1.0, False, False)


def test_keeps_what_the_snapshot_does_not_hold_and_sends_again_what_was_not_taken():
    e, pub = _experience()
    for t in range(1, 11):
        _store(e, t)
    _status(e, received=9, durable=4)
    _store(e, 11)  # trimming happens as transitions go out
    assert [t for t, _ in e.kept] == list(range(5, 12))
    pub.sent.clear()
    # The server came back (restarted from its snapshot): it has taken up to t = 6.
    threading.Timer(0.05, _status, (e, 6, 6)).start()
    e.resend(5.0, threading.Event())
    assert [Transition.decode(p).t for p in pub.sent] == [7, 8, 9, 10, 11] and e.resent == 5
    assert all(Transition.decode(p).incarnation == "me" for p in pub.sent)


def test_a_server_that_never_saw_this_incarnation_gets_everything_kept():
    e, pub = _experience()
    for t in range(1, 4):
        _store(e, t)
    pub.sent.clear()
    threading.Timer(0.05, _status, (e, 50, 50, "someone-else")).start()
    e.resend(5.0, threading.Event())
    assert [Transition.decode(p).t for p in pub.sent] == [1, 2, 3]


def test_a_transition_taken_as_a_stop_came_is_kept_unsent_for_the_checkpoint():
    # A whole run stopped: the server went first and the learner's wait for it ended on the signal.
    # Its time step t is taken (the checkpoint says t), so its transition must be in the checkpoint.
    e, pub = _experience()
    _store(e, 1)
    z = np.zeros(2, np.float32)
    assert e.store(2, z, z[:1], z, 1.0, False, True, send=False)  # an episode's end, books kept
    assert [Transition.decode(p).t for p in pub.sent] == [1] and e._episode.sent == []
    assert [t for t, _ in e.unsnapshotted()[-1][1]] == [1, 2] and (e.env_steps, e.books.episodes) == (2, 1)
