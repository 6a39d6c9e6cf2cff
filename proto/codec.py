"""How a message travels: msgspec Structs as msgpack maps, arrays as {dtype, shape, data}, one decoder per
message type, and a count of what was dropped. No other module calls msgpack or msgspec's codec.

A decoded message has passed msgspec's types and constraints (ints that are ints, floats within float32,
bounded strings, lists and maps, known fields only, the version and kind it names), the array checks
below (a known dtype, a shape that the bytes fill) and its own `check()`: the few rules about several
fields at once that types cannot say. Anything else raises DecodeError; receivers drop the message and
count it (RejectCounter). proto/messages.py defines the messages; proto/README.md describes the wire.
"""

from __future__ import annotations

import logging
import math
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgspec
import numpy as np

SCHEMA_VERSION = 3
"""2: msgspec Structs; unknown fields refused; the legacy `transition` message gone (1: until then)."""
FLOAT_MAX = float(np.finfo(np.float32).max)
# Every number of the protocol fits a float32: D stores transitions as float32, where a reward of 1e300
# would become inf and poison every mini-batch that holds it.
MAX_PAYLOAD = 64 << 20
"""Bytes a message may have (the largest real one, a sample reply at MAX_SAMPLE_TRANSITIONS, is ~8 MB)."""
MAX_ITEMS = 1 << 16  # elements of any one list or map
MAX_STR = 1 << 12  # characters of any one string
MAX_DIMS = 8

Finite = Annotated[float, msgspec.Meta(ge=-FLOAT_MAX, le=FLOAT_MAX)]  # NaN fails both bounds
Count = Annotated[int, msgspec.Meta(ge=0)]
Text = Annotated[str, msgspec.Meta(max_length=MAX_STR)]


class DecodeError(ValueError):
    """A message that cannot be accepted: wrong bytes, version, kind, field, shape or value."""

    def __init__(self, kind: str, reason: str):
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason


class Array(msgspec.Struct, forbid_unknown_fields=True):
    """An array on the wire: numpy's dtype string, its shape and its bytes (C order)."""

    dtype: Literal["<f4", "<f8", "<i4", "<i8", "|u1", "|b1", "<i2"]
    shape: Annotated[list[Count], msgspec.Meta(max_length=MAX_DIMS)]
    data: bytes


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        data = a.data.cast("B") if a.size else b""  # no copy: the encoder copies it into the message
        return Array(dtype=a.dtype.str, shape=list(a.shape), data=data)  # type: ignore[arg-type]
    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _dec_hook(tp: type, obj: Any) -> Any:
    if tp is np.ndarray:
        # convert() would take a str for `data` as base64: the wire's bytes are msgpack's bin only.
        if not isinstance(obj, dict) or not isinstance(obj.get("data"), bytes):
            raise ValueError("not an array: a map of dtype, shape and data (bytes)")
        try:
            a = msgspec.convert(obj, Array)
        except msgspec.ValidationError as exc:  # a ValueError gets its place in the message from msgspec
            raise ValueError(f"not an array: {exc}") from None
        dt = np.dtype(a.dtype)
        if len(a.data) != dt.itemsize * math.prod(a.shape):
            raise ValueError(f"{len(a.data)} bytes do not fill shape {a.shape} of {a.dtype}")
        return np.ndarray(a.shape, dt, buffer=a.data)  # a read-only view on the received bytes
    raise NotImplementedError(f"no decoding of {tp!r}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def finite(kind: str, name: str, arr: np.ndarray) -> None:
    """DecodeError unless every float of `arr` is finite and within float32 (what types cannot say of an
    array's contents)."""
    if arr.dtype.kind == "f" and arr.size and not (np.isfinite(arr).all()
                                                   and (arr.dtype.itemsize == 4 or np.abs(arr).max() <= FLOAT_MAX)):
        raise DecodeError(kind, f"field {name!r} holds non-finite numbers or numbers beyond float32")


def vector(kind: str, name: str, a: np.ndarray) -> None:
    if a.ndim != 1 or a.dtype != np.float32:
        raise DecodeError(kind, f"{name} must be a float32 vector, got {a.dtype} {a.shape}")


M = TypeVar("M", bound="Message")


class Message(msgspec.Struct, tag_field="kind", kw_only=True, forbid_unknown_fields=True):
    """Base of every wire message: `encode()` to bytes, `decode(bytes)` back, checked."""

    KIND: ClassVar[str] = ""  # the message's tag, its "kind" on the wire (set below each definition)
    v: Literal[3] = 3  # SCHEMA_VERSION

    def encode(self) -> bytes:
        return _ENCODER.encode(self)

    def encode_sized(self, array_bytes: int) -> bytearray:
        """The encoding, into a buffer made once at its size (`array_bytes` of arrays and a little more):
        a large message is written once, not grown into by doubling."""
        buf = bytearray(array_bytes + 4096)
        _ENCODER.encode_into(self, buf)  # truncates buf to the message
        return buf

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray) -> M:
        # Decoded as a union (with a kind no sender uses) so that the map must name its kind: a decoder of
        # one tagged type alone would take a map without one.
        msg = _decode(_decoder(cls | _Unnamed), cls.KIND, payload)
        if not isinstance(msg, cls):
            raise DecodeError(cls.KIND, f"kind {msg.KIND!r}, expected {cls.KIND!r}")
        return msg

    def check(self) -> None:
        """The message's rules about several fields, or its arrays' contents; raise DecodeError."""


class _Unnamed(Message, tag="-"):
    """No message: the union partner of Message.decode's decoders."""


_DECODERS: dict[Any, msgspec.msgpack.Decoder] = {}


def _decoder(tp: Any) -> msgspec.msgpack.Decoder:
    if tp not in _DECODERS:
        _DECODERS[tp] = msgspec.msgpack.Decoder(tp, dec_hook=_dec_hook)
    return _DECODERS[tp]


def _decode(decoder: msgspec.msgpack.Decoder, kind: str, payload: bytes | bytearray) -> Message:
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(kind, f"{len(payload)} bytes, over the limit of {MAX_PAYLOAD}")
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        where = str(exc)
        raise DecodeError(kind, f"schema version, expected {SCHEMA_VERSION} ({where})" if "`$.v`" in where
                          else where) from None
    except msgspec.DecodeError as exc:
        raise DecodeError(kind, f"not msgpack ({exc})") from None
    except (ValueError, TypeError, OverflowError) as exc:  # from an array's hook
        raise DecodeError(kind, f"cannot decode ({type(exc).__name__}: {str(exc)[:80]})") from None
    msg.check()
    return msg


def decode_one_of(classes: tuple[type[Message], ...], payload: bytes | bytearray) -> Message:
    """The message of whichever of `classes` the payload's kind names; a rejection in the name of the
    first when it names none of them."""
    union = classes[0] if len(classes) == 1 else typing_union(classes)
    return _decode(_decoder(union), classes[0].KIND, payload)


def typing_union(classes: tuple[type[Message], ...]) -> Any:
    import functools
    import operator

    return functools.reduce(operator.or_, classes)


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
                      key: str = "") -> Message | None:
        try:
            return decode_one_of(classes, payload)
        except DecodeError as exc:
            self.reject(exc.kind, exc.reason, key)
            return None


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


def layout_mismatch(params: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]]) -> str:
    """Why policy `params` do not fit a policy with these parameter shapes (float32), or '' if they do."""
    if set(params) != set(shapes):
        return f"parameter names {sorted(params)} != {sorted(shapes)}"
    for k, shape in shapes.items():
        if tuple(params[k].shape) != tuple(shape) or params[k].dtype != np.float32:
            return f"{k}: {params[k].dtype} {tuple(params[k].shape)}, expected float32 {tuple(shape)}"
    return ""
