"""Unit tests of proto/messages.py: round trips of every message, rejection of malformed input,
RejectCounter; and that `import proto` is this project's package."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import msgpack  # only to craft malformed payloads by hand
import numpy as np
import pytest

import proto
from proto import messages as pm
from proto.messages import (
    SCHEMA_VERSION,
    ChiefStatus,
    Control,
    DecodeError,
    DistanceReport,
    EpisodeReward,
    EvalResult,
    Guide,
    LearnerStatus,
    Message,
    PolicyReply,
    RejectCounter,
    ReplayStatus,
    RunIdentity,
    SampleReply,
    SampleRequest,
    TrainStats,
    Transition,
    Transitions,
    decode_one_of,
    sample_reply_buffer,
)

F4 = np.float32


def params() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"net.0.weight": rng.standard_normal((4, 3)).astype(F4), "net.0.bias": rng.standard_normal(4).astype(F4),
            "net.2.weight": rng.standard_normal((2, 4)).astype(F4), "net.2.bias": np.zeros(2, F4)}


def row(learner: int) -> dict:
    return dict(learner=learner, alive=learner != 2, t=750, env_steps=750, last_reward=1.5, mean_reward=None,
                episodes=3, updates_per_s=120.5, last_eval=None, phase="run")


def group(n: int = 5) -> Transitions:
    rows = np.random.default_rng(n).standard_normal((n, 11)).astype(F4)
    rows[:, -1] = [1.0 if j == n - 1 else 0.0 for j in range(n)]
    return Transitions(learner=2, t=40, rows=rows, truncated=np.zeros(n, bool), incarnation="ab12")


def samples() -> list[Message]:
    rng = np.random.default_rng(1)
    k, b = 2, 3
    return [
        Transition(learner=1, t=5, obs=np.array([0.1, 0.2, 0.3], F4), action=np.array([0.5, -0.5], F4),
                   reward=1.25, next_obs=np.array([0.4, 0.5, 0.6], F4), terminated=True, truncated=False),
        SampleRequest(learner=2, batches=4, batch_size=100),
        SampleReply(size=1000, obs_dim=4, rows=np.concatenate([
            rng.standard_normal((k, b, 4)), rng.uniform(-1, 1, (k, b, 2)), rng.standard_normal((k, b, 1)),
            rng.standard_normal((k, b, 4)), np.array([[0, 1, 0], [0, 0, 1]])[..., None]], axis=-1).astype(F4)),
        EpisodeReward(learner=0, t=100, episode=3, reward=-12.5, length=77),
        DistanceReport(learner=3, period=2, t=500, ref_period=1, distance=0.0123, env_steps=2000, updates=1000),
        EvalResult(learner=1, index=2, t=4000, env_steps=16000, mean_return=100.5, returns=[99.0, 102.0]),
        LearnerStatus(learner=2, t=300, env_steps=300, episodes=4, updates=1200, updates_per_s=400.25,
                      steps_per_s=100.5, transitions_sent=300, guide_period=1, last_reward=None, last_eval=3.5,
                      phase="wait"),
        PolicyReply(learner=0, t=250, period=1, params=params()),
        Guide(period=1, t=250, best=2, beta=2.0, params=params(), t_stop=5000, d_best=0.05, d_change=None),
        Control(command="exit", reason="budget spent", expected_transitions=20000),
        ChiefStatus(period=3, t=750, env_steps=3000, env_steps_budget=20000, beta=0.5, best=1,
                    learners=[row(0), row(1), row(2)], d_best=0.03, d_change=0.01, best_eval=None,
                    elapsed_s=12.5, phase="done"),
        ReplayStatus(size=10, capacity=100, inserts=10, sample_requests=2, batches_served=8, insert_rate=1.5,
                     sample_rate=0.5, rejected={"transition": 2, "sample_request": 1}, obs_dim=3, act_dim=2,
                     phase="done", received={"0": 7, "1": 9}, durable={"0": 5, "1": 5},
                     incarnations={"0": "a1", "1": "b2"}, duplicates=3),
        RunIdentity(digest="0123456789abcdef", config={"env": "Hopper-v5", "hidden": [400, 300], "period": 250,
                                                      "zenoh": None, "barrier": True, "tau": 0.005}),
        TrainStats(learner=1, t=500, updates=2000, updates_per_s=150.5,
                   means={"loss/critic": 0.25, "loss/policy": -3.5, "q": 3.25, "ipe/distance": 0.04},
                   incarnation="abc"),
        group(),
    ]


def assert_same(a, b):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert type(a) is type(b), (a, b)
        assert a == b


def test_samples_cover_every_message_class():
    def all_subclasses(c):
        out = set()
        for s in c.__subclasses__():
            out |= {s} | all_subclasses(s)
        return out

    in_module = {c for c in all_subclasses(Message) if c.__module__ == pm.__name__}
    assert {type(m) for m in samples()} == in_module
    assert len(in_module) == 15


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = msg.encode()
    assert isinstance(data, bytes)
    back = type(msg).decode(data)
    assert type(back) is type(msg)
    for f in dataclasses.fields(msg):
        assert_same(getattr(msg, f.name), getattr(back, f.name))
    # a bytearray payload decodes the same
    again = type(msg).decode(bytearray(data))
    for f in dataclasses.fields(msg):
        assert_same(getattr(msg, f.name), getattr(again, f.name))


def test_wire_layout():
    body = msgpack.unpackb(EpisodeReward(learner=0, t=1, episode=2, reward=3.0, length=4).encode(), raw=False)
    assert body == {"v": SCHEMA_VERSION, "kind": "episode", "learner": 0, "t": 1, "episode": 2, "reward": 3.0,
                    "length": 4}
    arr = msgpack.unpackb(samples()[0].encode(), raw=False)["obs"]
    assert arr == {"dtype": "<f4", "shape": [3], "data": np.array([0.1, 0.2, 0.3], F4).tobytes()}


def test_chief_status_rows():
    st = ChiefStatus.decode(samples()[10].encode())
    rows = st.rows()
    assert [r.learner for r in rows] == [0, 1, 2]
    assert rows[2].alive is False and rows[0].mean_reward is None and rows[1].updates_per_s == 120.5


def test_defaults_filled_when_absent_and_int_accepted_for_float():
    body = raw(LearnerStatus(learner=0, t=1, env_steps=1, episodes=0, updates=0, updates_per_s=0.0,
                             steps_per_s=0.0, transitions_sent=1, guide_period=0, last_reward=2.0, phase="done"))
    for name in ("last_reward", "last_eval", "phase"):
        del body[name]
    body["updates_per_s"] = 7
    st = LearnerStatus.decode(pack(body))
    assert st.last_reward is None and st.last_eval is None and st.phase == "run"
    assert st.updates_per_s == 7.0 and type(st.updates_per_s) is float
    body = raw(ReplayStatus(size=0, capacity=1, inserts=0, sample_requests=0, batches_served=0, insert_rate=0.0,
                            sample_rate=0.0))
    del body["rejected"]
    assert ReplayStatus.decode(pack(body)).rejected == {}


def test_decoded_arrays_are_zero_copy_views():
    tr = Transition.decode(samples()[0].encode())
    assert not tr.obs.flags.writeable


# --- rejection -----------------------------------------------------------------------------------

def raw(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def pack(body) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def rejects(cls, payload: bytes, contains: str = "") -> DecodeError:
    with pytest.raises(DecodeError) as ei:
        cls.decode(payload)
    err = ei.value
    assert isinstance(err, ValueError)
    assert err.kind == cls.KIND
    assert contains in err.reason, err.reason
    return err


def episode() -> EpisodeReward:
    return EpisodeReward(learner=0, t=100, episode=3, reward=-12.5, length=77)


def transition(**kw) -> Transition:
    base = dict(learner=1, t=5, obs=np.array([0.1, 0.2, 0.3], F4), action=np.array([0.5, -0.5], F4), reward=1.0,
                next_obs=np.array([0.4, 0.5, 0.6], F4), terminated=False, truncated=True)
    base.update(kw)
    return Transition(**base)


@pytest.mark.parametrize("payload", [b"\xc1", b"", b"\x92\x01", b"\xdd\xff\xff\xff\xff", episode().encode()[:-3],
                                     pack({1: 2})])
def test_reject_not_msgpack(payload):
    rejects(EpisodeReward, payload, "not msgpack")


@pytest.mark.parametrize("obj", [[1, 2, 3], 5, "episode", None, b"abc"])
def test_reject_non_map(obj):
    rejects(EpisodeReward, pack(obj), "not a map")


@pytest.mark.parametrize("version", [SCHEMA_VERSION + 1, 0, "1", None, "missing"])
def test_reject_wrong_schema_version(version):
    body = raw(episode())
    if version == "missing":
        del body["v"]
    else:
        body["v"] = version
    rejects(EpisodeReward, pack(body), "schema version")


@pytest.mark.parametrize("version", [True, 1.0])
def test_reject_schema_version_of_wrong_type(version):
    body = raw(episode())
    body["v"] = version
    rejects(EpisodeReward, pack(body), "schema version")


def test_reject_wrong_kind():
    rejects(DistanceReport, episode().encode(), "kind")
    body = raw(episode())
    del body["kind"]
    rejects(EpisodeReward, pack(body), "kind")
    body["kind"] = "Episode"
    rejects(EpisodeReward, pack(body), "kind")


@pytest.mark.parametrize("name", ["learner", "t", "episode", "reward", "length"])
def test_reject_missing_field(name):
    body = raw(episode())
    del body[name]
    err = rejects(EpisodeReward, pack(body), "missing field")
    assert repr(name) in err.reason


@pytest.mark.parametrize("cls,msg,name,value", [
    (EpisodeReward, episode(), "learner", "1"),  # string for an int
    (EpisodeReward, episode(), "learner", True),  # bool for an int
    (EpisodeReward, episode(), "t", 1.5),  # float for an int
    (EpisodeReward, episode(), "length", None),  # None for a non-optional int
    (EpisodeReward, episode(), "reward", "1.0"),  # string for a float
    (EpisodeReward, episode(), "reward", True),  # bool for a float
    (EpisodeReward, episode(), "reward", [1.0]),
    (Transition, transition(), "terminated", 1),  # int for a bool
    (Transition, transition(), "truncated", "yes"),
    (Transition, transition(), "obs", [0.1, 0.2, 0.3]),  # a list, not an array
    (Control, Control(command="exit"), "command", 1),  # int for a string
    (Control, Control(command="exit"), "reason", None),
    (EvalResult, samples()[5], "returns", 5.0),  # not a list
    (EvalResult, samples()[5], "returns", [1.0, "x"]),
    (ReplayStatus, samples()[11], "rejected", [1, 2]),  # not a map
    (ReplayStatus, samples()[11], "rejected", {"transition": 1.5}),
    (ReplayStatus, samples()[11], "rejected", {b"transition": 1}),  # bytes key
    (PolicyReply, samples()[7], "params", {"w": 1.0}),  # a map value that is not an array
    (LearnerStatus, samples()[6], "last_eval", "3.5"),  # optional float of the wrong type
    (ChiefStatus, samples()[10], "learners", [1, 2]),  # rows that are not maps
])
def test_reject_wrong_field_type(cls, msg, name, value):
    body = raw(msg)
    body[name] = value
    rejects(cls, pack(body), "")


def array_body(**kw) -> dict:
    body = raw(transition())
    body["obs"].update(kw)
    return body


@pytest.mark.parametrize("data", [b"\x00" * 11, b"\x00" * 13, b"", b"\x00" * 24])
def test_reject_array_byte_length(data):
    rejects(Transition, pack(array_body(data=data)), "bytes do not fill")


@pytest.mark.parametrize("dtype", ["<f2", ">f4", "|O", "<c8", "float32", 4])
def test_reject_unsupported_dtype(dtype):
    rejects(Transition, pack(array_body(dtype=dtype)), "unsupported dtype")


@pytest.mark.parametrize("shape", [[-3], "3", [3.0], [True], [1] * 9, None])
def test_reject_bad_array_shape(shape):
    rejects(Transition, pack(array_body(shape=shape)), "bad shape")


def test_reject_malformed_array_map():
    body = raw(transition())
    body["obs"]["extra"] = 1
    rejects(Transition, pack(body), "not an array")
    body = raw(transition())
    del body["obs"]["data"]
    rejects(Transition, pack(body), "not an array")
    body = raw(transition())
    body["obs"]["data"] = "abcdefghijkl"  # a str, not bytes
    rejects(Transition, pack(body), "not bytes")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_reject_non_finite_float(bad):
    rejects(EpisodeReward, EpisodeReward(learner=0, t=1, episode=1, reward=bad, length=1).encode(), "not finite")
    rejects(DistanceReport, DistanceReport(learner=0, period=1, t=1, ref_period=0, distance=bad, env_steps=1,
                                           updates=1).encode(), "not finite")
    g = samples()[8]
    rejects(Guide, dataclasses.replace(g, d_best=bad).encode(), "not finite")  # optional float
    rejects(Guide, dataclasses.replace(g, beta=bad).encode(), "not finite")
    rejects(EvalResult, dataclasses.replace(samples()[5], returns=[1.0, bad]).encode(), "not finite")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_reject_array_holding_non_finite(bad):
    rejects(Transition, transition(obs=np.array([0.1, bad, 0.3], F4)).encode(), "non-finite")
    rejects(Transition, transition(next_obs=np.array([0.1, 0.2, bad], F4)).encode(), "non-finite")
    reply = samples()[2]
    r = reply.rows.copy()
    r[1, 2, 6] = bad  # a reward
    rejects(SampleReply, dataclasses.replace(reply, rows=r).encode(), "non-finite")
    rows = group().rows.copy()
    rows[3, 1] = bad
    rejects(Transitions, dataclasses.replace(group(), rows=rows).encode(), "non-finite")
    p = params()
    p["net.2.bias"] = np.array([0.0, bad], F4)
    rejects(PolicyReply, PolicyReply(learner=0, t=1, period=0, params=p).encode(), "non-finite")
    rejects(Guide, dataclasses.replace(samples()[8], params=p).encode(), "non-finite")
    # float64 arrays are checked too
    body = raw(transition())
    body["obs"] = {"dtype": "<f8", "shape": [2], "data": np.array([1.0, bad]).tobytes()}
    rejects(Transition, pack(body), "non-finite")


@pytest.mark.parametrize("rows, obs_dim, why", [
    (np.zeros((2, 3), F4), 4, "float32 [k, B, width]"),  # not 3-D
    (np.zeros((2, 3, 11), np.float64), 4, "float32 [k, B, width]"),
    (np.zeros((2, 3, 10), F4), 4, "cannot hold"),  # no room for an action
    (np.zeros((2, 3, 11), F4), 0, "cannot hold"),
])
def test_reject_inconsistent_sample_reply(rows, obs_dim, why):
    rejects(SampleReply, SampleReply(size=1, obs_dim=obs_dim, rows=rows).encode(), why)


def test_a_reply_gathered_in_place_decodes_as_its_fields():
    for k, b in ((2, 3), (4, 256)):  # bin8/bin16 and bin32 when encoded the plain way
        rows = np.random.default_rng(k).standard_normal((k * b, 12)).astype(F4)
        rows[:, -1] = 0.0
        buf, view = sample_reply_buffer(size=77, obs_dim=4, batches=k, batch_size=b, width=12)
        view[:] = rows
        got = SampleReply.decode(bytes(buf))
        assert (got.size, got.obs_dim, got.act_dim, got.rows.shape) == (77, 4, 2, (k, b, 12))
        assert got.rows.tobytes() == rows.tobytes()
        assert np.array_equal(got.obs, rows.reshape(k, b, 12)[..., :4]) and np.array_equal(got.reward,
                                                                                        rows.reshape(k, b, 12)[..., 6])
        assert np.array_equal(got.next_obs, rows.reshape(k, b, 12)[..., 7:11])


@pytest.mark.parametrize("change, why", [
    (dict(rows=np.zeros((5, 11), np.float64)), "float32"),
    (dict(rows=np.zeros((0, 11), F4), truncated=np.zeros(0, bool)), "float32 [1.."),
    (dict(rows=np.zeros((1025, 11), F4), truncated=np.zeros(1025, bool)), "float32 [1.."),
    (dict(truncated=np.zeros(4, bool)), "one bool per row"),
    (dict(truncated=np.zeros(5, np.float32)), "one bool per row"),
    (dict(rows=np.full((5, 11), 0.5, F4)), "terminated column"),
])
def test_reject_bad_groups_of_transitions(change, why):
    rejects(Transitions, dataclasses.replace(group(), **change).encode(), why)


def test_one_of_several_kinds_is_decoded_by_its_kind_and_rejected_in_the_first_ones_name():
    g, one = group(), samples()[0]
    got = decode_one_of((Transition, Transitions), g.encode())
    assert isinstance(got, Transitions) and got.t_last == 44 and got.rows.tobytes() == g.rows.tobytes()
    assert isinstance(decode_one_of((Transition, Transitions), one.encode()), Transition)
    with pytest.raises(DecodeError) as e:
        decode_one_of((Transition, Transitions), EpisodeReward(learner=0, t=1, episode=1, reward=1.0,
                                                                length=1).encode())
    assert e.value.kind == "transition"
    with pytest.raises(DecodeError) as e:
        decode_one_of((Transition, Transitions), dataclasses.replace(g, truncated=np.zeros(2, bool)).encode())
    assert e.value.kind == "transitions"


def test_reject_transition_obs_shapes():
    rejects(Transition, transition(next_obs=np.zeros(4, F4)).encode(), "differ in shape")
    rejects(Transition, transition(obs=np.zeros(3, np.float64)).encode(), "float32 vector")
    rejects(Transition, transition(action=np.zeros((1, 2), F4)).encode(), "float32 vector")
    rejects(Transition, transition(obs=np.zeros((1, 3), F4), next_obs=np.zeros((1, 3), F4)).encode(),
            "float32 vector")


@pytest.mark.parametrize("command", ["restart", "", "EXIT", "exit "])
def test_reject_unknown_control_command(command):
    rejects(Control, Control(command=command).encode(), "unknown command")


@pytest.mark.parametrize("batches,batch_size", [(0, 100), (1025, 100), (4, 0), (4, 65537), (-1, 10)])
def test_reject_sample_request_out_of_range(batches, batch_size):
    rejects(SampleRequest, SampleRequest(learner=0, batches=batches, batch_size=batch_size).encode(), "out of range")


def test_reject_chief_status_bad_row():
    st = samples()[10]
    bad = dict(row(0))
    del bad["phase"]
    rejects(ChiefStatus, dataclasses.replace(st, learners=[row(1), bad]).encode(), "bad learner row")
    rejects(ChiefStatus, dataclasses.replace(st, learners=[dict(row(1), extra=1)]).encode(), "bad learner row")


# --- RejectCounter -------------------------------------------------------------------------------

def test_reject_counter_counts_per_kind_and_logs_once(caplog):
    log = logging.getLogger("test_unit_proto.reject")
    rc = RejectCounter(log)
    caplog.set_level(logging.WARNING, logger=log.name)
    assert rc.decode(EpisodeReward, b"\xc1", key="ipe/r/learner/0/episode") is None
    assert rc.decode(EpisodeReward, pack([1]), key="ipe/r/learner/1/episode") is None
    assert rc.decode(EpisodeReward, Control(command="exit").encode()) is None
    assert rc.decode(Transition, transition(next_obs=np.zeros(4, F4)).encode(), key="ipe/r/transitions/1") is None
    assert rc.counts == {"episode": 3, "transition": 1}
    records = [r for r in caplog.records if r.name == log.name]
    assert len(records) == 2
    assert all(r.levelno == logging.WARNING for r in records)
    text = [r.getMessage() for r in records]
    assert "episode" in text[0] and "ipe/r/learner/0/episode" in text[0] and "not msgpack" in text[0]
    assert "transition" in text[1] and "ipe/r/transitions/1" in text[1] and "differ in shape" in text[1]
    # a valid payload decodes, is not counted and logs nothing
    ok = rc.decode(EpisodeReward, episode().encode())
    assert isinstance(ok, EpisodeReward) and ok.length == 77
    assert rc.counts == {"episode": 3, "transition": 1}
    assert len([r for r in caplog.records if r.name == log.name]) == 2
    # reject() directly counts under the given kind
    rc.reject("guide", "test reason")
    rc.reject("guide", "again")
    assert rc.counts["guide"] == 2
    records = [r for r in caplog.records if r.name == log.name]
    assert len(records) == 3 and "test reason" in records[-1].getMessage() and "?" in records[-1].getMessage()


# --- the package ---------------------------------------------------------------------------------

def test_import_proto_is_this_project():
    assert proto.IS_IPE_PROTO is True
    here = Path(__file__).resolve().parents[1] / "proto"
    assert Path(proto.__file__).resolve().parent == here
    assert proto.Transition is Transition and proto.DecodeError is DecodeError


def test_layout_mismatch():
    shapes = {"w": (2, 3), "b": (2,)}
    ok = {"w": np.zeros((2, 3), np.float32), "b": np.zeros(2, np.float32)}
    assert proto.layout_mismatch(ok, shapes) == ""
    assert "names" in proto.layout_mismatch({"w": ok["w"]}, shapes)
    assert "expected float32 (2,)" in proto.layout_mismatch({**ok, "b": np.zeros(3, np.float32)}, shapes)
    assert "float64" in proto.layout_mismatch({**ok, "b": np.zeros(2, np.float64)}, shapes)


@pytest.mark.parametrize("bad", [1e300, -1e39, 3.5e38])
def test_reject_numbers_beyond_float32(bad):
    """Finite as float64 but inf as float32, which is how D stores a reward: rejected at the door."""
    rejects(Transition, transition(reward=bad).encode(), "beyond the float32 range")
    rejects(EpisodeReward, EpisodeReward(learner=0, t=1, episode=1, reward=bad, length=1).encode(), "float32")
    assert Transition.decode(transition(reward=3.4e38).encode()).reward == 3.4e38  # the largest float32 is fine


def test_reject_float64_arrays_beyond_float32():
    body = raw(transition())
    body["obs"] = {"dtype": "<f8", "shape": [3], "data": np.array([0.0, 1e300, 0.0]).tobytes()}
    rejects(Transition, pack(body), "beyond float32")


@pytest.mark.parametrize("batches,batch_size", [(64, 65536), (1024, 65536), (257, 256)])
def test_reject_sample_requests_over_the_reply_cap(batches, batch_size):
    """Each bound alone holds, their product is over MAX_SAMPLE_TRANSITIONS (65536 transitions)."""
    rejects(SampleRequest, SampleRequest(learner=0, batches=batches, batch_size=batch_size).encode(), "at most 65536")
    assert SampleRequest.decode(SampleRequest(learner=0, batches=256, batch_size=256).encode()).batches == 256


def test_every_decode_failure_is_a_decode_error():
    """A shape numpy refuses ([0, 2**63]: no bytes, but no such array) is a counted rejection, not a ValueError
    escaping the receiver."""
    body = raw(transition())
    body["obs"] = {"dtype": "<f4", "shape": [0, 2**63], "data": b""}
    rejects(Transition, pack(body), "cannot decode")


def test_reject_oversized_and_flooding_payloads():
    assert pm.MAX_PAYLOAD == 64 << 20
    rejects(Transition, b"\x00" * (pm.MAX_PAYLOAD + 1), "over the limit")
    # 20 MB of msgpack nils: refused by the container bound before they become 20 million objects.
    flood = b"\xdd" + (20_000_000).to_bytes(4, "big") + b"\xc0" * 20_000_000
    rejects(Transition, flood, "not msgpack")
