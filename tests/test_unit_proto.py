"""Unit tests of proto/messages.py and proto/codec.py: round trips of every message, the wire's layout,
rejection of malformed input by the types and by each message's own checks, RejectCounter; and that
`import proto` is this project's package."""

from __future__ import annotations

import logging
from pathlib import Path

import msgpack  # only to craft malformed payloads by hand
import msgspec
import numpy as np
import pytest

import proto
from proto import codec
from proto import messages as pm
from proto.codec import SCHEMA_VERSION, DecodeError, Message, RejectCounter, decode_one_of
from proto.messages import (
    Budget,
    ChiefStatus,
    Control,
    DistanceReport,
    EpisodeReward,
    EvalAck,
    EvalResult,
    Guide,
    LearnerRow,
    LearnerStatus,
    PolicyReply,
    ReplayStatus,
    RunIdentity,
    SampleReply,
    SampleRequest,
    Steps,
    StepsAck,
    TrainStats,
    Transitions,
)
from proto.rows import RowLayout, row_of

F4 = np.float32
replace = msgspec.structs.replace


def params() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"net.0.weight": rng.standard_normal((4, 3)).astype(F4), "net.0.bias": rng.standard_normal(4).astype(F4),
            "net.2.weight": rng.standard_normal((2, 4)).astype(F4), "net.2.bias": np.zeros(2, F4)}


def row(learner: int) -> LearnerRow:
    return LearnerRow(learner=learner, alive=learner != 2, t=750, env_steps=750, last_reward=1.5, mean_reward=None,
                      episodes=3, updates_per_s=120.5, last_eval=None, phase="run")


def group(n: int = 5) -> Transitions:
    rows = np.random.default_rng(n).standard_normal((n, 11)).astype(F4)
    rows[:, -1] = [1.0 if j == n - 1 else 0.0 for j in range(n)]
    return Transitions(learner=2, t=40, rows=rows, truncated=np.zeros(n, bool), incarnation="ab12")


def reply() -> SampleReply:
    rng = np.random.default_rng(1)
    k, b = 2, 3
    return SampleReply(size=1000, obs_dim=4, rows=np.concatenate([
        rng.standard_normal((k, b, 4)), rng.uniform(-1, 1, (k, b, 2)), rng.standard_normal((k, b, 1)),
        rng.standard_normal((k, b, 4)), np.array([[0, 1, 0], [0, 0, 1]])[..., None]], axis=-1).astype(F4))


def samples() -> list[Message]:
    return [
        group(),
        SampleRequest(learner=2, batches=4, batch_size=100),
        reply(),
        EpisodeReward(learner=0, t=100, episode=3, reward=-12.5, length=77),
        DistanceReport(learner=3, period=2, t=500, ref_period=1, distance=0.0123, env_steps=2000, updates=1000),
        EvalResult(learner=1, index=2, t=4000, env_steps=16000, mean_return=100.5, returns=[99.0, 102.0]),
        LearnerStatus(learner=2, t=300, env_steps=300, episodes=4, updates=1200, updates_per_s=400.25,
                      steps_per_s=100.5, transitions_sent=300, guide_period=1, last_reward=None, last_eval=3.5,
                      phase="wait"),
        PolicyReply(learner=0, t=250, period=1, params=params()),
        Guide(period=1, t=250, best=2, beta=2.0, params=params(), budget_seq=3, d_best=0.05, d_change=None),
        Control(command="exit", reason="budget spent", expected_transitions=20000),
        ChiefStatus(period=3, t=750, env_steps=3000, env_steps_budget=20000, beta=0.5, best=1,
                    learners=[row(0), row(1), row(2)], d_best=0.03, d_change=0.01, best_eval=None,
                    elapsed_s=12.5, phase="done", curve=[[4000.0, 10.0, 5.0]], betas=[1.0, 0.5]),
        ReplayStatus(size=10, capacity=100, inserts=10, sample_requests=2, batches_served=8, insert_rate=1.5,
                     sample_rate=0.5, rejected={"transitions": 2, "sample_request": 1}, obs_dim=3, act_dim=2,
                     phase="done", received={"0": 7, "1": 9}, durable={"0": 5, "1": 5},
                     incarnations={"0": "a1", "1": "b2"}, duplicates=3),
        RunIdentity(digest="0123456789abcdef", config={"env": "Hopper-v5", "hidden": [400, 300], "period": 250,
                                                      "zenoh": None, "barrier": True, "tau": 0.005}),
        TrainStats(learner=1, t=500, updates=2000, updates_per_s=150.5,
                   means={"loss/critic": 0.25, "loss/policy": -3.5, "q": 3.25, "ipe/distance": 0.04},
                   incarnation="abc"),
        Steps(learner=2, incarnation="a1", seq=7, born=1.8e9, t=2300, env_steps=300, transitions_sent=290, eval_index=3,
              done=True, resumed_at=2000, held_incarnation="a0", held_t=2100),
        StepsAck(learner=2, incarnation="a1", seq=7),
        EvalAck(learner=1, index=2),
        Budget(t_stop=5000, seq=3),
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
    in_module = {c for c in Message.__subclasses__() if c.__module__ == pm.__name__}
    assert {type(m) for m in samples()} == in_module
    assert len(in_module) == 18
    assert all(c.KIND == c.__struct_config__.tag for c in in_module)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = msg.encode()
    assert isinstance(data, bytes)
    for payload in (data, bytearray(data)):  # a bytearray payload decodes the same
        back = type(msg).decode(payload)
        assert type(back) is type(msg)
        for name in msg.__struct_fields__:
            assert_same(getattr(msg, name), getattr(back, name))


def test_wire_layout():
    body = msgpack.unpackb(EpisodeReward(learner=0, t=1, episode=2, reward=3.0, length=4).encode(), raw=False)
    assert body == {"v": SCHEMA_VERSION, "kind": "episode", "learner": 0, "t": 1, "episode": 2, "reward": 3.0,
                    "length": 4}
    assert SCHEMA_VERSION == 3
    arr = msgpack.unpackb(group().encode(), raw=False)["truncated"]
    assert arr == {"dtype": "|b1", "shape": [5], "data": np.zeros(5, bool).tobytes()}


def test_chief_status_rows():
    st = ChiefStatus.decode(samples()[10].encode())
    assert [r.learner for r in st.learners] == [0, 1, 2]
    assert st.learners[2].alive is False and st.learners[0].mean_reward is None
    assert st.learners[1].updates_per_s == 120.5


def test_defaults_filled_when_absent_and_int_accepted_for_float():
    body = raw(LearnerStatus(learner=0, t=1, env_steps=1, episodes=0, updates=0, updates_per_s=0.0,
                             steps_per_s=0.0, transitions_sent=1, guide_period=0, last_reward=2.0, phase="done"))
    for name in ("last_reward", "last_eval", "phase"):
        del body[name]
    body["updates_per_s"] = 7
    st = LearnerStatus.decode(pack(body))
    assert st.last_reward is None and st.last_eval is None and st.phase == "run"
    assert st.updates_per_s == 7.0 and type(st.updates_per_s) is float


def test_decoded_arrays_are_views_of_the_received_bytes():
    g = Transitions.decode(group().encode())
    assert not g.rows.flags.writeable


def test_the_row_layout_is_the_one_of_every_holder():
    lay = RowLayout(obs_dim=3, act_dim=2)
    r = row_of([0.1, 0.2, 0.3], [0.5, -0.5], 1.25, [0.4, 0.5, 0.6], True)
    assert r.dtype == F4 and len(r) == lay.width == 10
    f = lay.fields(r)
    assert f.obs.tolist() == pytest.approx([0.1, 0.2, 0.3]) and f.action.tolist() == [0.5, -0.5]
    assert f.reward == 1.25 and f.next_obs.tolist() == pytest.approx([0.4, 0.5, 0.6]) and f.terminated == 1.0
    got = RowLayout.of_width(reply().rows.shape[-1], 4)
    assert got == RowLayout(4, 2)
    assert np.array_equal(got.fields(reply().rows).reward, reply().rows[..., 6])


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


@pytest.mark.parametrize("payload", [b"\xc1", b"", b"\x92\x01", b"\xdd\xff\xff\xff\xff", episode().encode()[:-3]])
def test_reject_not_msgpack(payload):
    rejects(EpisodeReward, payload, "")


@pytest.mark.parametrize("obj", [[1, 2, 3], 5, "episode", None, b"abc", {1: 2}])
def test_reject_non_map(obj):
    rejects(EpisodeReward, pack(obj), "")


@pytest.mark.parametrize("version", [SCHEMA_VERSION + 1, 1, 0, "2", None, True, 2.0])
def test_reject_wrong_schema_version(version):
    body = raw(episode())
    body["v"] = version
    rejects(EpisodeReward, pack(body), "schema version")


def test_a_missing_version_is_this_one():
    body = raw(episode())
    del body["v"]
    assert EpisodeReward.decode(pack(body)).v == SCHEMA_VERSION


def test_reject_wrong_kind():
    rejects(DistanceReport, episode().encode(), "$.kind")
    body = raw(episode())
    del body["kind"]
    rejects(EpisodeReward, pack(body), "kind")
    body["kind"] = "Episode"
    rejects(EpisodeReward, pack(body), "$.kind")


@pytest.mark.parametrize("name", ["learner", "t", "episode", "reward", "length"])
def test_reject_missing_field(name):
    body = raw(episode())
    del body[name]
    err = rejects(EpisodeReward, pack(body), "missing required field")
    assert name in err.reason


def test_reject_unknown_field():
    body = raw(episode())
    body["extra"] = 1
    rejects(EpisodeReward, pack(body), "unknown field")


@pytest.mark.parametrize("cls,msg,name,value", [
    (EpisodeReward, episode(), "learner", "1"),  # string for an int
    (EpisodeReward, episode(), "learner", True),  # bool for an int
    (EpisodeReward, episode(), "t", 1.5),  # float for an int
    (EpisodeReward, episode(), "length", None),  # None for a non-optional int
    (EpisodeReward, episode(), "reward", "1.0"),  # string for a float
    (EpisodeReward, episode(), "reward", True),  # bool for a float
    (EpisodeReward, episode(), "reward", [1.0]),
    (Transitions, group(), "rows", [0.1, 0.2, 0.3]),  # a list, not an array
    (Control, Control(command="exit"), "command", 1),  # int for a string
    (Control, Control(command="exit"), "command", "restart"),  # a command it does not know
    (Control, Control(command="exit"), "reason", None),
    (EvalResult, samples()[5], "returns", 5.0),  # not a list
    (EvalResult, samples()[5], "returns", [1.0, "x"]),
    (ReplayStatus, samples()[11], "rejected", [1, 2]),  # not a map
    (ReplayStatus, samples()[11], "rejected", {"transitions": 1.5}),
    (ReplayStatus, samples()[11], "rejected", {b"transitions": 1}),  # bytes key
    (PolicyReply, samples()[7], "params", {"w": 1.0}),  # a map value that is not an array
    (LearnerStatus, samples()[6], "last_eval", "3.5"),  # optional float of the wrong type
    (ChiefStatus, samples()[10], "learners", [1, 2]),  # rows that are not maps
    (SampleRequest, samples()[1], "batches", 0),  # out of its range
    (SampleRequest, samples()[1], "batch_size", 65537),
])
def test_reject_wrong_field_type(cls, msg, name, value):
    body = raw(msg)
    body[name] = value
    rejects(cls, pack(body), f"$.{name}")


def array_body(**kw) -> dict:
    body = raw(group())
    body["rows"].update(kw)
    return body


@pytest.mark.parametrize("data", [b"\x00" * 11, b"\x00" * 221, b"", b"\x00" * 440])
def test_reject_array_byte_length(data):
    rejects(Transitions, pack(array_body(data=data)), "bytes do not fill")


@pytest.mark.parametrize("dtype", ["<f2", ">f4", "|O", "<c8", "float32", 4])
def test_reject_unsupported_dtype(dtype):
    rejects(Transitions, pack(array_body(dtype=dtype)), "dtype")


@pytest.mark.parametrize("shape", [[-3], "3", [3.0], [True], [1] * 9, None])
def test_reject_bad_array_shape(shape):
    rejects(Transitions, pack(array_body(shape=shape)), "shape")


def test_reject_malformed_array_map():
    body = array_body(extra=1)
    rejects(Transitions, pack(body), "extra")
    body = raw(group())
    del body["rows"]["data"]
    rejects(Transitions, pack(body), "data")
    body = raw(group())
    body["rows"]["data"] = "abcdefghijkl"  # a str, not bytes
    rejects(Transitions, pack(body), "data")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf"), 1e300, -1e39, 3.5e38])
def test_reject_floats_not_finite_or_beyond_float32(bad):
    """Finite as float64 but inf as float32 is how D would store a reward of 1e300: rejected at the door."""
    rejects(EpisodeReward, EpisodeReward(learner=0, t=1, episode=1, reward=bad, length=1).encode(), "$.reward")
    rejects(DistanceReport, DistanceReport(learner=0, period=1, t=1, ref_period=0, distance=bad, env_steps=1,
                                           updates=1).encode(), "$.distance")
    g = samples()[8]
    rejects(Guide, replace(g, d_best=bad).encode(), "$.d_best")  # optional float
    rejects(Guide, replace(g, beta=bad).encode(), "$.beta")
    rejects(EvalResult, replace(samples()[5], returns=[1.0, bad]).encode(), "$.returns")
    assert EpisodeReward.decode(replace(episode(), reward=3.4e38).encode()).reward == 3.4e38


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_reject_arrays_holding_non_finite(bad):
    r = reply().rows.copy()
    r[1, 2, 6] = bad  # a reward
    rejects(SampleReply, replace(reply(), rows=r).encode(), "non-finite")
    p = params()
    p["net.2.bias"] = np.array([0.0, bad], F4)
    rejects(PolicyReply, PolicyReply(learner=0, t=1, period=0, params=p).encode(), "non-finite")
    rejects(Guide, replace(samples()[8], params=p).encode(), "non-finite")
    rows = group().rows.copy()
    rows[3, 1] = bad
    with pytest.raises(DecodeError, match="non-finite"):  # the replay server's check, on a drain's rows
        Transitions.check_rows(Transitions.decode(replace(group(), rows=rows).encode()).rows)


def test_reject_float64_arrays_beyond_float32():
    with pytest.raises(DecodeError, match="beyond float32"):
        codec.finite("x", "a", np.array([0.0, 1e300]))


@pytest.mark.parametrize("rows, obs_dim, why", [
    (np.zeros((2, 3), F4), 4, "float32 [k, B, width]"),  # not 3-D
    (np.zeros((2, 3, 11), np.float64), 4, "float32 [k, B, width]"),
    (np.zeros((2, 3, 10), F4), 4, "cannot hold"),  # no room for an action
])
def test_reject_inconsistent_sample_reply(rows, obs_dim, why):
    rejects(SampleReply, SampleReply(size=1, obs_dim=obs_dim, rows=rows).encode(), why)
    rejects(SampleReply, SampleReply(size=1, obs_dim=0, rows=np.zeros((2, 3, 11), F4)).encode(), "$.obs_dim")


@pytest.mark.parametrize("change, why", [
    (dict(rows=np.zeros((5, 11), np.float64)), "float32"),
    (dict(rows=np.zeros((0, 11), F4), truncated=np.zeros(0, bool)), "float32 [1.."),
    (dict(rows=np.zeros((1025, 11), F4), truncated=np.zeros(1025, bool)), "float32 [1.."),
    (dict(truncated=np.zeros(4, bool)), "one bool per row"),
    (dict(truncated=np.zeros(5, np.float32)), "one bool per row"),
])
def test_reject_bad_groups_of_transitions(change, why):
    rejects(Transitions, replace(group(), **change).encode(), why)


def test_the_terminated_column_holds_0_or_1():
    with pytest.raises(DecodeError, match="terminated column"):
        Transitions.check_rows(np.full((5, 11), 0.5, F4))
    Transitions.check_rows(group().rows)


def test_one_of_several_kinds_is_decoded_by_its_kind_and_rejected_in_the_first_ones_name():
    g = group()
    got = decode_one_of((Transitions, SampleRequest), g.encode())
    assert isinstance(got, Transitions) and got.t_last == 44 and got.rows.tobytes() == g.rows.tobytes()
    assert isinstance(decode_one_of((Transitions, SampleRequest), samples()[1].encode()), SampleRequest)
    with pytest.raises(DecodeError) as e:
        decode_one_of((Transitions, SampleRequest), episode().encode())
    assert e.value.kind == "transitions"


@pytest.mark.parametrize("batches,batch_size", [(65, 1024), (1024, 65), (257, 256)])
def test_reject_sample_requests_over_the_reply_cap(batches, batch_size):
    """Each bound alone holds, their product is over MAX_SAMPLE_TRANSITIONS (65536 transitions)."""
    rejects(SampleRequest, SampleRequest(learner=0, batches=batches, batch_size=batch_size).encode(), "at most 65536")
    assert SampleRequest.decode(SampleRequest(learner=0, batches=256, batch_size=256).encode()).batches == 256


def test_reject_chief_status_bad_row():
    body = raw(samples()[10])
    del body["learners"][1]["phase"]
    rejects(ChiefStatus, pack(body), "phase")
    body = raw(samples()[10])
    body["learners"][0]["extra"] = 1
    rejects(ChiefStatus, pack(body), "extra")
    body = raw(samples()[10])
    body["curve"] = [[1.0, 2.0]]
    rejects(ChiefStatus, pack(body), "$.curve")


def test_every_decode_failure_is_a_decode_error():
    """A shape numpy refuses ([0, 2**63]: no bytes, but no such array) is a counted rejection, not a ValueError
    escaping the receiver."""
    body = array_body(shape=[0, 2**63], data=b"")
    rejects(Transitions, pack(body), "")


def test_reject_oversized_and_flooding_payloads():
    assert codec.MAX_PAYLOAD == 64 << 20
    rejects(Transitions, b"\x00" * (codec.MAX_PAYLOAD + 1), "over the limit")
    flood = b"\xdd" + (20_000_000).to_bytes(4, "big") + b"\xc0" * 20_000_000  # 20 MB of nils: not a message
    rejects(Transitions, flood, "")


# --- RejectCounter -------------------------------------------------------------------------------

def test_reject_counter_counts_per_kind_and_logs_once(caplog):
    log = logging.getLogger("test_unit_proto.reject")
    rc = RejectCounter(log)
    caplog.set_level(logging.WARNING, logger=log.name)
    assert rc.decode(EpisodeReward, b"\xc1", key="ipe/r/learner/0/episode") is None
    assert rc.decode(EpisodeReward, pack([1]), key="ipe/r/learner/1/episode") is None
    assert rc.decode(EpisodeReward, Control(command="exit").encode()) is None
    assert rc.decode(Transitions, replace(group(), truncated=np.zeros(4, bool)).encode(),
                     key="ipe/r/transitions/1") is None
    assert rc.counts == {"episode": 3, "transitions": 1}
    records = [r for r in caplog.records if r.name == log.name]
    assert len(records) == 2
    assert all(r.levelno == logging.WARNING for r in records)
    text = [r.getMessage() for r in records]
    assert "episode" in text[0] and "ipe/r/learner/0/episode" in text[0]
    assert "transitions" in text[1] and "ipe/r/transitions/1" in text[1] and "one bool per row" in text[1]
    # a valid payload decodes, is not counted and logs nothing
    ok = rc.decode(EpisodeReward, episode().encode())
    assert isinstance(ok, EpisodeReward) and ok.length == 77
    assert rc.counts == {"episode": 3, "transitions": 1}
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
    assert proto.Transitions is Transitions and proto.DecodeError is DecodeError


def test_layout_mismatch():
    shapes = {"w": (2, 3), "b": (2,)}
    ok = {"w": np.zeros((2, 3), np.float32), "b": np.zeros(2, np.float32)}
    assert proto.layout_mismatch(ok, shapes) == ""
    assert "names" in proto.layout_mismatch({"w": ok["w"]}, shapes)
    assert "expected float32 (2,)" in proto.layout_mismatch({**ok, "b": np.zeros(3, np.float32)}, shapes)
    assert "float64" in proto.layout_mismatch({**ok, "b": np.zeros(2, np.float64)}, shapes)
