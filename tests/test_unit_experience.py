"""learner.experience.Experience's books of what it sent: it gathers transitions into groups, keeps what
the replay server's last snapshot does not hold, and after the server was gone sends again, in order,
what the server has not taken."""

from __future__ import annotations

import collections
import threading
from types import SimpleNamespace

import numpy as np

from learner import experience as xp
from learner.core import EpisodeBooks
from learner.experience import Experience
from proto import ReplayStatus, Transitions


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
    e.kept_transitions = 0
    e._rows, e._truncated, e._t0, e._since = [], [], 0, 0.0
    e.inherited = []
    e._acks, e._status, e._statuses = threading.Condition(), None, 0
    return e, pub


def _status(e: Experience, received: int, durable: int, incarnation: str = "me") -> None:
    st = ReplayStatus(size=0, capacity=1, inserts=0, sample_requests=0, batches_served=0, insert_rate=0.0,
                      sample_rate=0.0, received={"1": received}, durable={"1": durable},
                      incarnations={"1": incarnation})
    e.rejects = SimpleNamespace(decode=lambda cls, payload, key: st)
    e._on_status(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b""), key_expr="k"))


def _store(e: Experience, t: int, group: bool = True) -> None:
    """Transition t, sent as a group of its own (`group`) as a slow learner's are (GROUP_S passes each step)."""
    z = np.full(2, t, np.float32)
    e.store(t, z, z[:1], z, 1.0, False, False)
    if group:
        e.send_group()


def _ts(payloads: list[bytes]) -> list[int]:
    """The time steps of the groups sent, in order."""
    return [t for p in payloads for t in range(Transitions.decode(p).t, Transitions.decode(p).t_last + 1)]


def test_keeps_what_the_snapshot_does_not_hold_and_sends_again_what_was_not_taken():
    e, pub = _experience()
    for t in range(1, 11):
        _store(e, t)
    _status(e, received=9, durable=4)
    _store(e, 11)  # trimming happens as transitions go out
    assert [t for t, _, _ in e.kept] == list(range(5, 12)) and e.kept_transitions == 7
    pub.sent.clear()
    # The server came back (restarted from its snapshot): it has taken up to t = 6.
    threading.Timer(0.05, _status, (e, 6, 6)).start()
    e.resend(5.0, threading.Event())
    assert _ts(pub.sent) == [7, 8, 9, 10, 11] and e.resent == 5
    assert all(Transitions.decode(p).incarnation == "me" for p in pub.sent)


def test_a_server_that_never_saw_this_incarnation_gets_everything_kept():
    e, pub = _experience()
    for t in range(1, 4):
        _store(e, t)
    pub.sent.clear()
    threading.Timer(0.05, _status, (e, 50, 50, "someone-else")).start()
    e.resend(5.0, threading.Event())
    assert _ts(pub.sent) == [1, 2, 3]


def test_a_transition_taken_as_a_stop_came_is_kept_unsent_for_the_checkpoint():
    # A whole run stopped: the server went first and the learner's wait for it ended on the signal.
    # Its time step t is taken (the checkpoint says t), so its transition must be in the checkpoint.
    e, pub = _experience()
    _store(e, 1)
    z = np.zeros(2, np.float32)
    assert e.store(2, z, z[:1], z, 1.0, False, True, send=False)  # an episode's end, books kept
    e.send_group(send=False)
    assert _ts(pub.sent) == [1] and e._episode.sent == [] and e.transitions_sent == 1
    assert [t for t, _, _ in e.unsnapshotted()[-1][1]] == [1, 2] and (e.env_steps, e.books.episodes) == (2, 1)


def test_a_group_goes_when_full_or_old_and_the_checkpoint_holds_one_being_gathered():
    e, pub = _experience()
    for t in range(1, xp.GROUP_MAX):
        _store(e, t, group=False)
    assert not e.due and e.pending == xp.GROUP_MAX - 1
    # Not sent yet, but a checkpoint taken now holds it, as one group.
    (inc, kept), = e.unsnapshotted()
    assert inc == "me" and [(t, n) for t, _, n in kept] == [(xp.GROUP_MAX - 1, xp.GROUP_MAX - 1)]
    assert _ts([kept[0][1]]) == list(range(1, xp.GROUP_MAX)) and e.pending == xp.GROUP_MAX - 1
    _store(e, xp.GROUP_MAX, group=False)
    assert e.due
    e.send_group()
    assert _ts(pub.sent) == list(range(1, xp.GROUP_MAX + 1)) and len(pub.sent) == 1 and not e.due
    g = Transitions.decode(pub.sent[0])
    # D's rows as the server stores them: [obs | action | reward | next_obs | terminated]
    assert g.rows.shape == (xp.GROUP_MAX, 2 + 1 + 1 + 2 + 1) and g.rows[4].tolist() == [5, 5, 5, 1, 5, 5, 0]
    _store(e, 100, group=False)
    assert not e.due
    e._since -= xp.GROUP_S  # its first transition is GROUP_S old
    assert e.due


def test_a_resumed_learner_sends_again_the_groups_the_restored_d_lacks_and_counts_their_transitions():
    e, pub = _experience()
    e._resumed, e.predecessor, e._transition = True, None, pub
    e.i, e.incarnation = 1, "new"
    old = _experience()[0]
    for t in range(1, 9):
        old.store(t, np.full(2, t, np.float32), np.zeros(1, np.float32), np.zeros(2, np.float32), 1.0, False, False)
        if t % 4 == 0:
            old.send_group()  # groups 1-4 and 5-8
    # A checkpoint of groups: (last t, the group's payload, its rows) per group, and another incarnation's.
    e.inherit([("me", old.unsnapshotted()[-1][1]), ("older", [(3, b"x", 1)])])
    assert [(t, n) for t, _, n in e.inherited[0][1]] == [(4, 4), (8, 4)] and e.inherited[1][1][0][2] == 1
    e.inherited = e.inherited[:1]
    threading.Timer(0.05, _status, (e, 6, 6, "me")).start()  # the restored D holds up to t = 6
    e.resend_inherited(5.0, threading.Event())
    # The group 5-8 goes again whole (the server drops its 5 and 6); 2 transitions were lacking.
    assert _ts(pub.sent) == [5, 6, 7, 8] and e.resent == 2 and e.inherited == []
