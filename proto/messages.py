"""Typed, versioned wire messages (msgpack). No other module calls msgpack.

Each message is a dataclass. On the wire it is a msgpack map::

    {"v": SCHEMA_VERSION, "kind": "<kind>", <field>: <value>, ...}

Arrays travel as ``{"dtype": "<f4", "shape": [..], "data": <bytes>}``; a dict of arrays (policy
parameters) as a map of such. Decoding checks the version, the kind, every field's type, array
dtype/shape/byte length, and that floats and float arrays are finite. Anything else raises
:class:`DecodeError`; receivers drop the message and count it (see :class:`RejectCounter`).

The replay server's bulk message, :class:`Transitions`, is first tried with a msgspec decoder whose
types make the same structural checks in C; what it refuses (or anything it is unsure of) goes the
general way, which accepts or gives the reason, so that both ways accept exactly the same messages.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgpack
import msgspec
import numpy as np

SCHEMA_VERSION = 1
_ALLOWED_DTYPES = {"<f4", "<f8", "<i4", "<i8", "|u1", "|b1", "<i2"}
_MAX_DIMS = 8
# Every number of the protocol fits a float32: D stores transitions as float32, where a reward of
# 1e300 would become inf and poison every mini-batch that holds it.
FLOAT_MAX = float(np.finfo(np.float32).max)
MAX_PAYLOAD = 64 << 20
"""Bytes a message may have (the largest real one, a sample reply at the cap below, is ~8 MB)."""
MAX_SAMPLE_TRANSITIONS = 1 << 16
"""batches x batch_size of one sample request (Hopper: ~8 MB of reply)."""
_MAX_ITEMS = 1 << 16  # elements of any one msgpack array or map
_MAX_STR = 1 << 12  # characters of any one string


class DecodeError(ValueError):
    """A message that cannot be accepted: wrong bytes, version, kind, field, shape or value."""

    def __init__(self, kind: str, reason: str):
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason


# --- arrays --------------------------------------------------------------------------------------

def _enc_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
_DTYPES = {s: np.dtype(s) for s in _ALLOWED_DTYPES}


def _dec_array(kind: str, name: str, obj: Any, finite: bool) -> np.ndarray:
    # Every message the replay server takes passes here: each check is one C-level call where it can be.
    if not isinstance(obj, dict) or obj.keys() != _ARRAY_KEYS:
        raise DecodeError(kind, f"field {name!r} is not an array")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    dt = _DTYPES.get(dtype) if isinstance(dtype, str) else None
    if dt is None:
        raise DecodeError(kind, f"field {name!r} has unsupported dtype {dtype!r}")
    # type() is int: a bool is not a dimension (isinstance(True, int) holds).
    if (not isinstance(shape, list) or len(shape) > _MAX_DIMS
            or not all(type(d) is int and d >= 0 for d in shape)):
        raise DecodeError(kind, f"field {name!r} has a bad shape {shape!r}")
    if not isinstance(data, bytes):
        raise DecodeError(kind, f"field {name!r} data is not bytes")
    return _view(kind, name, dt, shape, data, finite)


def _view(kind: str, name: str, dt: np.dtype, shape: list[int], data: bytes, finite: bool) -> np.ndarray:
    """The array of `data`, once its type checks are made: its byte length, and its finiteness (`finite`)."""
    if len(data) != dt.itemsize * math.prod(shape):
        raise DecodeError(kind, f"field {name!r}: {len(data)} bytes do not fill shape {shape} of {dt.str}")
    # Zero-copy view on the received bytes (read-only); consumers copy only where they must.
    arr: np.ndarray = np.ndarray(shape, dt, buffer=data)
    if finite:
        check_finite(kind, name, arr)
    return arr


def check_finite(kind: str, name: str, arr: np.ndarray) -> None:
    """DecodeError unless every float of `arr` is finite and within the float32 range."""
    # A finite float32 is within the float32 range already: only wider floats need the second pass.
    if arr.dtype.kind == "f" and arr.size and not (np.isfinite(arr).all()
                                                   and (arr.dtype.itemsize == 4 or np.abs(arr).max() <= FLOAT_MAX)):
        raise DecodeError(kind, f"field {name!r} holds non-finite numbers or numbers beyond float32")


# --- the generic codec ---------------------------------------------------------------------------

def union_member(tp: Any) -> tuple[Any, bool] | None:
    """For a Union type hint (`X | None`): its first member other than None, and whether None is one of
    its members; None for any other hint. Decoding here and the --config file (proto/configfile.py)
    take optional fields alike."""
    if typing.get_origin(tp) not in (typing.Union, types.UnionType):
        return None
    args = typing.get_args(tp)
    return next(a for a in args if a is not type(None)), type(None) in args


Check = typing.Callable[[str, str, Any, bool], Any]
_CHECKERS: dict[Any, Check] = {}


def _check_scalar(kind: str, name: str, tp: Any, value: Any, finite: bool) -> Any:
    """`value` as a field of type `tp` takes it, or DecodeError."""
    return _checker(tp)(kind, name, value, finite)


def _checker(tp: Any) -> Check:
    """The check of type `tp`, worked out from the type hint once: decoding a message then costs a call
    per field, not an inspection of its hint (the replay server decodes thousands a second)."""
    c = _CHECKERS.get(tp)
    if c is None:
        c = _CHECKERS[tp] = _make_checker(tp)
    return c


def _make_checker(tp: Any) -> Check:
    union = union_member(tp)
    if union is not None:
        member, optional = union
        inner = _checker(member)
        if not optional:
            return inner
        return lambda kind, name, value, finite: None if value is None else inner(kind, name, value, finite)
    origin = typing.get_origin(tp)
    if tp is np.ndarray:
        return lambda kind, name, value, finite: _dec_array(kind, name, value, finite)
    if tp is bool:
        def check_bool(kind: str, name: str, value: Any, finite: bool) -> Any:
            if not isinstance(value, bool):
                raise DecodeError(kind, f"field {name!r} must be a bool")
            return value
        return check_bool
    if tp is int:
        def check_int(kind: str, name: str, value: Any, finite: bool) -> Any:
            if not isinstance(value, int) or isinstance(value, bool):
                raise DecodeError(kind, f"field {name!r} must be an int")
            return value
        return check_int
    if tp is float:
        def check_float(kind: str, name: str, value: Any, finite: bool) -> Any:
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise DecodeError(kind, f"field {name!r} must be a number")
            value = float(value)
            if finite and not math.isfinite(value):
                raise DecodeError(kind, f"field {name!r} is not finite")
            if finite and abs(value) > FLOAT_MAX:
                raise DecodeError(kind, f"field {name!r} is beyond the float32 range")
            return value
        return check_float
    if tp is str:
        def check_str(kind: str, name: str, value: Any, finite: bool) -> Any:
            if not isinstance(value, str):
                raise DecodeError(kind, f"field {name!r} must be a string")
            return value
        return check_str
    if origin is dict:
        vc = _checker(typing.get_args(tp)[1])

        def check_dict(kind: str, name: str, value: Any, finite: bool) -> Any:
            if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
                raise DecodeError(kind, f"field {name!r} must be a map with string keys")
            return {k: vc(kind, f"{name}.{k}", v, finite) for k, v in value.items()}
        return check_dict
    if origin is list:
        ec = _checker(typing.get_args(tp)[0])

        def check_list(kind: str, name: str, value: Any, finite: bool) -> Any:
            if not isinstance(value, list):
                raise DecodeError(kind, f"field {name!r} must be a list")
            return [ec(kind, f"{name}[]", v, finite) for v in value]
        return check_list
    if tp is Any:
        return lambda kind, name, value, finite: value
    raise TypeError(f"unsupported field type {tp!r}")  # a bug in a message class, not bad input


def _enc_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _enc_array(value)
    if isinstance(value, dict):
        return {k: _enc_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_enc_value(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


M = TypeVar("M", bound="Message")


@dataclass
class Message:
    """Base of every wire message: encode() to bytes, decode(bytes) back, with validation."""

    KIND: ClassVar[str] = ""
    # Fields whose float values may legitimately be non-finite (none by default).
    NONFINITE_OK: ClassVar[frozenset[str]] = frozenset()

    def encode(self) -> bytes:
        body = {"v": SCHEMA_VERSION, "kind": self.KIND}
        for f in dataclasses.fields(self):
            body[f.name] = _enc_value(getattr(self, f.name))
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray) -> M:
        try:
            return cls._decode(payload)
        except DecodeError:
            raise
        except Exception as exc:  # whatever else a crafted payload provokes is a rejection too
            raise DecodeError(cls.KIND, f"cannot decode ({type(exc).__name__}: {str(exc)[:80]})") from None

    @classmethod
    def _decode(cls: type[M], payload: bytes | bytearray) -> M:
        fast = cls._fast(payload, True)
        return fast if fast is not None else cls._from_body(_unpack(cls.KIND, payload))

    @classmethod
    def _fast(cls: type[M], payload: bytes | bytearray, values: bool) -> M | None:
        """The message, by a quicker way that accepts only what _from_body accepts; None where that way
        does not decide (the general way then does). None for every class but the ones that have one."""
        return None

    @classmethod
    def _from_body(cls: type[M], body: dict, values: bool = True) -> M:
        """`values`: False leaves the value checks (finiteness, check_values) to the caller, who runs them
        on many messages at once (the replay server: Transitions.check_rows)."""
        kind = cls.KIND
        v = body.get("v")
        if type(v) is not int or v != SCHEMA_VERSION:  # True == 1 and 1.0 == 1 in Python: check the type
            raise DecodeError(kind, f"schema version {body.get('v')!r}, expected {SCHEMA_VERSION}")
        if body.get("kind") != kind:
            raise DecodeError(kind, f"kind {body.get('kind')!r}, expected {kind!r}")
        fields = {}
        for name, check, required, finite in _fields_of(cls):
            if name not in body:
                if required:
                    raise DecodeError(kind, f"missing field {name!r}")
                continue
            fields[name] = check(kind, name, body[name], finite and values)
        msg = cls(**fields)
        msg.check()
        if values:
            msg.check_values()
        return msg

    def check(self) -> None:
        """Cross-field checks of a decoded message's types and shapes; raise DecodeError."""

    def check_values(self) -> None:
        """Checks of the values beyond their finiteness (checked as the fields were decoded); DecodeError."""


def _unpack(kind: str, payload: bytes | bytearray) -> dict:
    """The msgpack map of a message, bounded; DecodeError (in the name of `kind`) for anything else."""
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(kind, f"{len(payload)} bytes, over the limit of {MAX_PAYLOAD}")
    try:
        # Bounded containers: a payload of a million nils is refused before it is a million objects.
        body = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, max_array_len=_MAX_ITEMS,
                               max_map_len=_MAX_ITEMS, max_str_len=_MAX_STR, max_bin_len=MAX_PAYLOAD)
    except Exception as exc:  # msgpack raises several types for garbage
        raise DecodeError(kind, f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise DecodeError(kind, "not a map")
    return body


def decode_one_of(classes: tuple[type[Message], ...], payload: bytes | bytearray,
                  defer: tuple[type[Message], ...] = ()) -> Message:
    """The message of whichever of `classes` the payload's kind names, unpacked once; a payload that
    names none of them is a rejection in the name of the first. A class in `defer` comes back with its
    value checks not run: the caller runs them (Message._from_body)."""
    for c in classes:
        fast = c._fast(payload, c not in defer)
        if fast is not None:
            return fast
    body = _unpack(classes[0].KIND, payload)
    kind = body.get("kind")
    cls = classes[0]
    for c in classes:
        if c.KIND == kind:
            cls = c
            break
    try:
        return cls._from_body(body, cls not in defer)
    except DecodeError:
        raise
    except Exception as exc:
        raise DecodeError(cls.KIND, f"cannot decode ({type(exc).__name__}: {str(exc)[:80]})") from None


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


_FIELDS: dict[type, list[tuple[str, Check, bool, bool]]] = {}


def _fields_of(cls: type) -> list[tuple[str, Check, bool, bool]]:
    """Per field of message class `cls`: its name, its check, whether it is required, whether its floats
    must be finite."""
    if cls not in _FIELDS:
        hints = _hints(cls)
        _FIELDS[cls] = [(f.name, _checker(hints[f.name]),
                         f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING,
                         f.name not in getattr(cls, "NONFINITE_OK", frozenset())) for f in dataclasses.fields(cls)]
    return _FIELDS[cls]


def _vector(kind: str, name: str, a: np.ndarray) -> None:
    if a.ndim != 1 or a.dtype != np.float32:
        raise DecodeError(kind, f"{name} must be a float32 vector, got {a.dtype} {a.shape}")


# --- learner -> replay ---------------------------------------------------------------------------

@dataclass
class Transition(Message):
    """One environment step of learner `learner` at time step `t` (gymnasium semantics)."""

    KIND: ClassVar[str] = "transition"
    learner: int
    t: int
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    incarnation: str = ""
    """Random id of the learner process: the replay server drops a transition it already holds (same
    incarnation, t not above the last it took), so that a learner may send again what a lapse lost."""

    def check(self) -> None:
        for name in ("obs", "action", "next_obs"):
            _vector(self.KIND, name, getattr(self, name))
        if self.obs.shape != self.next_obs.shape:
            raise DecodeError(self.KIND, "obs and next_obs differ in shape")


MAX_GROUP = 1024
"""Transitions one Transitions message may carry (a learner sends at most learner/experience.py's GROUP_MAX)."""


class _WireArray(msgspec.Struct, forbid_unknown_fields=True):
    """An array as it travels (_enc_array), with the structural checks of _dec_array that types can make."""

    dtype: str
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=_MAX_DIMS)]
    data: bytes

    def view(self, kind: str, name: str, finite: bool) -> np.ndarray:
        dt = _DTYPES.get(self.dtype)
        if dt is None:
            raise DecodeError(kind, f"field {name!r} has unsupported dtype {self.dtype!r}")
        return _view(kind, name, dt, self.shape, self.data, finite)


class _WireTransitions(msgspec.Struct, forbid_unknown_fields=True):
    """A Transitions message's map. msgspec refuses a bool or a float for an int, a key that is not a
    string, a field it does not know (the general way ignores one, within msgpack's bounds), trailing
    bytes; duplicate keys: the last one wins, as in msgpack."""

    v: int
    kind: Literal["transitions"]
    learner: int
    t: int
    rows: _WireArray
    truncated: _WireArray
    incarnation: Annotated[str, msgspec.Meta(max_length=_MAX_STR)] = ""


_TRANSITIONS_WIRE = msgspec.msgpack.Decoder(_WireTransitions)


@dataclass
class Transitions(Message):
    """Environment steps t, t + 1, ..., t + n - 1 of learner `learner`, one row each as D stores them:
    [obs | action | reward | next_obs | terminated] (replay/buffer.py), plus each step's truncation flag.
    What a learner sends: its steps in small groups, so that the server decodes, checks and inserts a
    group at a time (learner/experience.py says when a group goes)."""

    KIND: ClassVar[str] = "transitions"
    learner: int
    t: int
    rows: np.ndarray
    truncated: np.ndarray
    incarnation: str = ""

    @property
    def t_last(self) -> int:
        return self.t + len(self.rows) - 1

    @classmethod
    def _fast(cls, payload: bytes | bytearray, values: bool) -> Transitions | None:
        # The replay server decodes thousands of these a second: the map's structure is checked in C.
        if len(payload) > MAX_PAYLOAD:
            return None
        try:
            w = _TRANSITIONS_WIRE.decode(payload)
            if w.v != SCHEMA_VERSION:
                return None
            msg = cls(learner=w.learner, t=w.t, rows=w.rows.view(cls.KIND, "rows", values),
                      truncated=w.truncated.view(cls.KIND, "truncated", values), incarnation=w.incarnation)
            msg.check()
            if values:
                msg.check_values()
        except (msgspec.MsgspecError, DecodeError):
            return None  # the general way gives the reason
        return msg

    def check(self) -> None:
        r = self.rows
        if r.ndim != 2 or r.dtype != np.float32 or not 1 <= r.shape[0] <= MAX_GROUP or r.shape[1] < 5:
            raise DecodeError(self.KIND, f"rows must be float32 [1..{MAX_GROUP}, width >= 5], got {r.dtype} {r.shape}")
        if self.truncated.dtype != np.bool_ or self.truncated.shape != (r.shape[0],):
            raise DecodeError(self.KIND, "truncated must be one bool per row")

    def check_values(self) -> None:
        self.check_rows(self.rows, finite=False)  # finite: checked as the rows were decoded

    @classmethod
    def check_rows(cls, rows: np.ndarray, finite: bool = True) -> None:
        """The value checks of rows [n, width]: finite numbers within float32 and a terminated column of 0
        or 1. Any number of groups' rows at once: the replay server checks a drain's groups together."""
        if finite:
            check_finite(cls.KIND, "rows", rows)
        done = rows[:, -1]
        # Every non-zero is a one: NaN is non-zero and not one.
        if np.count_nonzero(done) != np.count_nonzero(done == 1.0):
            raise DecodeError(cls.KIND, "the terminated column must hold 0 or 1")


@dataclass
class SampleRequest(Message):
    """Ask the replay server for `batches` uniform mini-batches of `batch_size` transitions."""

    KIND: ClassVar[str] = "sample_request"
    learner: int
    batches: int
    batch_size: int

    def check(self) -> None:
        if not (1 <= self.batches <= 1024 and 1 <= self.batch_size <= 65536
                and self.batches * self.batch_size <= MAX_SAMPLE_TRANSITIONS):
            raise DecodeError(self.KIND, f"batches {self.batches} x batch_size {self.batch_size} out of range "
                              f"(at most {MAX_SAMPLE_TRANSITIONS} transitions a reply)")


@dataclass
class SampleReply(Message):
    """k mini-batches of B transitions as D stores them: rows [k, B, width], each row
    [obs | action | reward | next_obs | terminated] with obs of `obs_dim` (replay/buffer.py). One array,
    so that the server gathers the rows straight into the reply's bytes (`sample_reply_buffer`); the
    fields are views of it."""

    KIND: ClassVar[str] = "sample_reply"
    size: int
    obs_dim: int
    rows: np.ndarray

    @property
    def act_dim(self) -> int:
        return self.rows.shape[-1] - 2 * self.obs_dim - 2

    @property
    def obs(self) -> np.ndarray:
        return self.rows[..., :self.obs_dim]

    @property
    def action(self) -> np.ndarray:
        return self.rows[..., self.obs_dim:self.obs_dim + self.act_dim]

    @property
    def reward(self) -> np.ndarray:
        return self.rows[..., self.obs_dim + self.act_dim]

    @property
    def next_obs(self) -> np.ndarray:
        return self.rows[..., self.obs_dim + self.act_dim + 1:-1]

    @property
    def terminated(self) -> np.ndarray:
        return self.rows[..., -1]

    def check(self) -> None:
        if self.rows.dtype != np.float32 or self.rows.ndim != 3:
            raise DecodeError(self.KIND, f"rows must be float32 [k, B, width], got {self.rows.dtype} {self.rows.shape}")
        if self.obs_dim < 1 or self.act_dim < 1:
            raise DecodeError(self.KIND, f"rows of width {self.rows.shape[-1]} cannot hold obs of {self.obs_dim}, "
                              "an action, a reward and next_obs")


_REPLY_HEADS: dict[tuple[int, int, int, int], tuple[bytes, int]] = {}


def _uint(x: int, width: int) -> bytes:
    """msgpack's encoding of 0 <= x < 128 in `width` bytes (all decode as the same int)."""
    return {1: bytes([x]), 2: b"\xcc" + x.to_bytes(1, "big"), 3: b"\xcd" + x.to_bytes(2, "big"),
            5: b"\xce" + x.to_bytes(4, "big")}[width]


def sample_reply_buffer(size: int, obs_dim: int, batches: int, batch_size: int, width: int
                        ) -> tuple[bytearray, np.ndarray]:
    """An encoded SampleReply whose rows are still to be written: its bytes, and a writable float32 view
    [batches * batch_size, width] of the rows inside them. The replay server gathers a sample into the
    view (one copy from D, none to encode); the bytes then decode as `SampleReply(size, obs_dim, rows)`."""
    n = batches * batch_size * width * 4
    shape = (obs_dim, batches, batch_size, width)
    if shape not in _REPLY_HEADS:
        pk = msgpack.Packer(use_bin_type=True)
        # `v` and `obs_dim` in whichever of msgpack's widths puts the rows at a multiple of 4 bytes:
        # numpy gathers into an unaligned view through a copy of its own.
        for wv, wo in ((a, b) for a in (1, 2, 3, 5) for b in (1, 2, 3, 5)):
            head = pk.pack_map_header(5) + pk.pack("v") + _uint(SCHEMA_VERSION, wv) + b"".join(
                pk.pack(x) for x in ("kind", SampleReply.KIND, "size"))
            at = len(head) + 1
            # `size` as a uint32 always, so the head is the same for every size: made once per shape,
            # its size patched in. The array's map last, its data last in it: bin32's header, then the rows.
            head += b"\xce\0\0\0\0" + pk.pack("obs_dim") + _uint(obs_dim, wo) + pk.pack("rows")
            head += pk.pack_map_header(3) + b"".join(pk.pack(x) for x in (
                "dtype", "<f4", "shape", [batches, batch_size, width], "data")) + b"\xc6" + n.to_bytes(4, "big")
            if len(head) % 4 == 0:
                break
        _REPLY_HEADS[shape] = head, at
    head, at = _REPLY_HEADS[shape]
    buf = bytearray(len(head) + n)
    buf[:len(head)] = head
    buf[at:at + 4] = size.to_bytes(4, "big")
    return buf, np.frombuffer(buf, np.float32, offset=len(head)).reshape(batches * batch_size, width)


# --- learner -> chief ----------------------------------------------------------------------------

@dataclass
class EpisodeReward(Message):
    """An episode of learner `learner` ended at time step `t` with return `reward`."""

    KIND: ClassVar[str] = "episode"
    learner: int
    t: int
    episode: int
    reward: float
    length: int


@dataclass
class DistanceReport(Message):
    """At t = period * M: E_{s~D}[D(pi^i(s), pi^b(s))] against the reference phi^b of guide `ref_period` (eq. 3, 4)."""

    KIND: ClassVar[str] = "report"
    learner: int
    period: int
    t: int
    ref_period: int
    distance: float
    env_steps: int
    updates: int
    incarnation: str = ""
    """Random id of the learner process: a restarted learner's steps add to its predecessor's."""


@dataclass
class EvalResult(Message):
    """Deterministic evaluation of learner `learner`'s policy at `env_steps` (section 4.2)."""

    KIND: ClassVar[str] = "eval"
    learner: int
    index: int
    t: int
    env_steps: int
    mean_return: float
    returns: list[float]
    params: dict[str, np.ndarray] = field(default_factory=dict)
    """phi as it was evaluated (the chief writes the run's policy files from it: chief/exports.py)."""
    seed: int = 0
    """Episode e of the evaluation was reset with seed + e."""


@dataclass
class LearnerStatus(Message):
    """Periodic status of one learner."""

    KIND: ClassVar[str] = "learner_status"
    learner: int
    t: int
    env_steps: int
    episodes: int
    updates: int
    updates_per_s: float
    steps_per_s: float
    transitions_sent: int
    guide_period: int
    last_reward: float | None = None
    last_eval: float | None = None
    phase: str = "run"
    """'wait' (at the barrier or start), 'run', 'done'."""
    incarnation: str = ""
    """Random id of the learner process: a restarted learner's steps add to its predecessor's."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Malformed messages this learner dropped, per kind."""
    evals: int = 0
    """Evaluation results this process has published (results sent again not counted)."""
    eval_index: int = 0
    """The index of the newest evaluation result this learner has published (0: none), kept across its
    restarts. Results go out in index order: a chief that holds this one holds every one it announces, and
    waits for it before it writes the curve's last rows."""
    update_s: float = 0.0
    """Seconds this process has spent inside gradient updates (its share of the wall time: how busy it is)."""
    resumed_at: int = -1
    """The t of the checkpoint this process went on from (-1: none): its predecessors took every step up to
    it, also those the chief had not heard of when they ended."""
    held_incarnation: str = ""
    held_t: int = -1
    """A resumed process: the incarnation of this learner whose transitions D held last when it resumed
    (before it sent any), and the last t of it there (-1: none). That one took every step up to it."""


@dataclass
class TrainStats(Message):
    """Learner `learner`'s training statistics over the updates since its previous TrainStats, sent at
    every t = kM after updates began: the mean of each value its algorithm's update returns."""

    KIND: ClassVar[str] = "train_stats"
    learner: int
    t: int
    updates: int
    """Updates this process has done in all (the statistics cover those since the previous message)."""
    updates_per_s: float
    means: dict[str, float]
    """Slash-named means, e.g. loss/critic, loss/policy, q, ipe/distance (TD3); alpha (SAC v2)."""
    incarnation: str = ""


@dataclass
class PolicyReply(Message):
    """Learner `learner`'s policy parameters phi^i (state-dict order), snapshotted at time step `t`."""

    KIND: ClassVar[str] = "policy"
    learner: int
    t: int
    period: int
    params: dict[str, np.ndarray]


# --- chief -> everyone ---------------------------------------------------------------------------

@dataclass
class Guide(Message):
    """Guide k: the best learner b, beta and phi^b for period k+1 (section 3; docs/design.md, "The period
    protocol", step 4).

    `best` is -1 for guide 0 (before any selection: phi^b is the common initialisation,
    Algorithm 1 line 1). `t_stop` is the time step at which learners stop: the chief moves it
    when learners die so that the run still spends its environment-step budget.
    """

    KIND: ClassVar[str] = "guide"
    period: int
    t: int
    best: int
    beta: float
    params: dict[str, np.ndarray]
    t_stop: int
    d_best: float | None = None
    d_change: float | None = None


@dataclass
class Control(Message):
    """`exit`: the run is over; `expected_transitions` tells the replay server what must have arrived."""

    KIND: ClassVar[str] = "control"
    command: str
    reason: str = ""
    expected_transitions: int = 0

    def check(self) -> None:
        if self.command not in ("exit",):
            raise DecodeError(self.KIND, f"unknown command {self.command!r}")


@dataclass
class LearnerRow:
    """One learner's line in the chief's status (not a message on its own)."""

    learner: int
    alive: bool
    t: int
    env_steps: int
    last_reward: float | None
    mean_reward: float | None
    episodes: int
    updates_per_s: float
    last_eval: float | None
    phase: str


@dataclass
class ChiefStatus(Message):
    """The chief's view of the run, published every --status-period seconds (0.5 s)."""

    KIND: ClassVar[str] = "chief_status"
    period: int
    t: int
    env_steps: int
    env_steps_budget: int
    beta: float
    best: int
    learners: list[dict[str, Any]]
    d_best: float | None = None
    d_change: float | None = None
    best_eval: float | None = None
    elapsed_s: float = 0.0
    phase: str = "run"
    """'start' (waiting for learners), 'run', 'done'."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Malformed messages the chief dropped, per kind."""
    curve: list[list[float]] = field(default_factory=list)
    """The run's last (up to 60) curve.csv rows, oldest first: [environment steps, max return over learners,
    mean return over learners] (what the watcher's charts show)."""
    betas: list[float] = field(default_factory=list)
    """beta of the last (up to 60) period steps, oldest first."""

    def rows(self) -> list[LearnerRow]:
        hints = _hints(LearnerRow)
        out = []
        for d in self.learners:
            if not isinstance(d, dict) or set(d) != set(hints):
                raise DecodeError(self.KIND, f"bad learner row: {d!r}")
            out.append(LearnerRow(**{k: _check_scalar(self.KIND, f"learners[].{k}", hints[k], v, True)
                                     for k, v in d.items()}))
        return out

    def check(self) -> None:
        self.rows()
        if len(self.curve) > 1024 or len(self.betas) > 1024 or any(len(r) != 3 for r in self.curve):
            raise DecodeError(self.KIND, "curve rows must be [env_steps, max, mean], at most 1024 of them and of betas")


@dataclass
class RunIdentity(Message):
    """The chief's reply on `chief/identity`: the run's configuration without each process's own fields
    (RunConfig.run_fields) and its digest. A learner whose own differ refuses to join."""

    KIND: ClassVar[str] = "run_identity"
    digest: str
    config: dict[str, Any]


@dataclass
class ReplayStatus(Message):
    """The replay server's counters."""

    KIND: ClassVar[str] = "replay_status"
    size: int
    capacity: int
    inserts: int
    sample_requests: int
    batches_served: int
    insert_rate: float
    sample_rate: float
    rejected: dict[str, int] = field(default_factory=dict)
    obs_dim: int = 0
    act_dim: int = 0
    phase: str = "run"
    received: dict[str, int] = field(default_factory=dict)
    """Per learner id: the last t taken from its current incarnation (`incarnations`)."""
    durable: dict[str, int] = field(default_factory=dict)
    """Per learner id: the last t of that incarnation in the last complete snapshot of D (what a crash of the
    server cannot lose; `received` when snapshots are off). A learner keeps what it sent after it, to send
    again to a server restarted from that snapshot."""
    incarnations: dict[str, str] = field(default_factory=dict)
    duplicates: int = 0
    """Transitions dropped because D already held them (sent again after a lapse)."""


# --- receiving side ------------------------------------------------------------------------------

def layout_mismatch(params: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]]) -> str:
    """Why policy `params` do not fit a policy with these parameter shapes (float32), or '' if they do."""
    if set(params) != set(shapes):
        return f"parameter names {sorted(params)} != {sorted(shapes)}"
    for k, shape in shapes.items():
        if tuple(params[k].shape) != tuple(shape) or params[k].dtype != np.float32:
            return f"{k}: {params[k].dtype} {tuple(params[k].shape)}, expected float32 {tuple(shape)}"
    return ""


def params_digest(params: dict[str, np.ndarray]) -> str:
    """A short fingerprint of policy parameters (names, shapes and float32 bytes, in name order): two
    processes holding equal parameters, bit for bit, log equal digests."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(params):
        a = np.ascontiguousarray(params[k], dtype=np.float32)
        h.update(f"{k}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


class RejectCounter:
    """Counts rejected messages per kind and logs the first of each kind once."""

    def __init__(self, log: logging.Logger):
        self.log = log
        self.counts: dict[str, int] = {}

    def reject(self, kind: str, reason: str, key: str = "") -> None:
        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        if n == 1:
            self.log.warning("dropped a malformed %s message on %s: %s (further ones are only counted)",
                             kind, key or "?", reason)

    def decode(self, cls: type[M], payload: bytes | bytearray, key: str = "") -> M | None:
        try:
            return cls.decode(payload)
        except DecodeError as exc:
            self.reject(cls.KIND, exc.reason, key)
            return None

    def decode_one_of(self, classes: tuple[type[Message], ...], payload: bytes | bytearray,
                      key: str = "", defer: tuple[type[Message], ...] = ()) -> Message | None:
        try:
            return decode_one_of(classes, payload, defer)
        except DecodeError as exc:
            self.reject(exc.kind, exc.reason, key)
            return None
