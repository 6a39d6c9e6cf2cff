"""The quick decode of a Transitions message (msgspec, proto/messages.py) accepts exactly what the general
decode accepts, with the same fields: on hand-made hostile maps and on a seeded flood of byte flips."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from proto import Transition, Transitions
from proto.messages import DecodeError, _unpack, decode_one_of

F4 = np.float32


def body(n: int = 4) -> dict:
    rows = np.random.default_rng(n).standard_normal((n, 9)).astype(F4)
    rows[:, -1] = [1.0 if j == n - 1 else 0.0 for j in range(n)]
    msg = Transitions(learner=1, t=40, rows=rows, truncated=np.zeros(n, bool), incarnation="ab12")
    return msgpack.unpackb(msg.encode(), raw=False)


def general(payload: bytes) -> Transitions | DecodeError:
    try:
        return Transitions._from_body(_unpack(Transitions.KIND, payload))
    except DecodeError as exc:
        return exc
    except Exception as exc:  # what Message.decode turns into a DecodeError
        return DecodeError(Transitions.KIND, type(exc).__name__)


def same(a: Transitions, b: Transitions) -> bool:
    return (a.learner, a.t, a.incarnation, a.rows.dtype, a.rows.shape, a.rows.tobytes(), a.truncated.tobytes()) == (
        b.learner, b.t, b.incarnation, b.rows.dtype, b.rows.shape, b.rows.tobytes(), b.truncated.tobytes())


def agree(payload: bytes) -> str:
    """'both' (both accept, the same message), 'general' (only the general way: the quick one passed it
    on), 'neither'; an AssertionError when the quick way accepts what the general one refuses."""
    fast, slow = Transitions._fast(payload, True), general(payload)
    if fast is None:
        return "neither" if isinstance(slow, DecodeError) else "general"
    assert not isinstance(slow, DecodeError), f"the quick decode accepted what the general one refuses: {slow}"
    assert same(fast, slow)
    return "both"


def test_a_valid_group_is_decoded_the_quick_way_and_equal():
    payload = msgpack.packb(body(), use_bin_type=True)
    assert agree(payload) == "both"
    assert isinstance(decode_one_of((Transition, Transitions), payload), Transitions)


HOSTILE = {
    "v as bool": {"v": True}, "v 2": {"v": 2}, "v float": {"v": 1.0},
    "learner bool": {"learner": False}, "learner float": {"learner": 1.5}, "learner str": {"learner": "1"},
    "t nil": {"t": None}, "t huge": {"t": 2**64 - 1}, "learner negative": {"learner": -2**63},
    "incarnation bytes": {"incarnation": b"ab"}, "incarnation long": {"incarnation": "x" * 5000},
    "rows not a map": {"rows": [1, 2]}, "rows extra key": {"rows": {**body()["rows"], "x": 1}},
    "rows dtype f8": {"rows": {**body()["rows"], "dtype": "<f8"}},
    "rows dtype odd": {"rows": {**body()["rows"], "dtype": ">f4"}},
    "rows shape bool": {"rows": {**body()["rows"], "shape": [True, 9]}},
    "rows shape negative": {"rows": {**body()["rows"], "shape": [-4, -9]}},
    "rows shape long": {"rows": {**body()["rows"], "shape": [1] * 9 + [36]}},
    "rows shape 1-d": {"rows": {**body()["rows"], "shape": [36]}},
    "rows data str": {"rows": {**body()["rows"], "data": "abc"}},
    "rows data short": {"rows": {**body()["rows"], "data": body()["rows"]["data"][:-4]}},
    "rows nan": {"rows": {**body()["rows"], "data": np.full(36, np.nan, F4).tobytes()}},
    "terminated 2": {"rows": {**body()["rows"], "data": np.full(36, 2.0, F4).tobytes()}},
    "truncated float": {"truncated": {**body()["truncated"], "dtype": "<f4", "data": bytes(16)}},
    "truncated short": {"truncated": {**body()["truncated"], "shape": [3], "data": bytes(3)}},
    "extra field": {"extra": 1}, "kind transition": {"kind": "transition"},
}


# Both ways take any int for a learner id or a t (the replay server checks the id against the run's).
BOTH = {"learner negative", "t huge"}
GENERAL_ONLY = {"extra field"}  # the general way ignores a field it does not know; the quick one passes it on


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_map_is_refused_or_decoded_alike(name):
    b = {**body(), **HOSTILE[name]}
    want = "both" if name in BOTH else "general" if name in GENERAL_ONLY else "neither"
    assert agree(msgpack.packb(b, use_bin_type=True)) == want


@pytest.mark.parametrize("drop", ["v", "kind", "learner", "t", "rows", "truncated", "incarnation"])
def test_a_map_missing_a_field_is_refused_or_decoded_alike(drop):
    b = body()
    del b[drop]
    assert agree(msgpack.packb(b, use_bin_type=True)) == ("both" if drop == "incarnation" else "neither")


def test_a_flood_of_flipped_bytes_is_refused_or_decoded_alike():
    """Seeded: every single-byte change of a valid payload's head and of random places in its rows."""
    rng = np.random.default_rng(20261218)
    payload = msgpack.packb(body(), use_bin_type=True)
    seen = {"both": 0, "general": 0, "neither": 0}
    for _ in range(4000):
        b = bytearray(payload)
        i = int(rng.integers(0, 120)) if rng.random() < 0.7 else int(rng.integers(0, len(b)))
        b[i] = int(rng.integers(0, 256))
        seen[agree(bytes(b))] += 1
    assert seen["both"] > 0 and seen["neither"] > 0, seen
    # The quick way decides nearly everything the general way accepts.
    assert seen["general"] <= seen["both"] // 10, seen
