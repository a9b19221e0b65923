"""Wire codec of the RFM service: msgpack messages checked against ``schemas/``.

Pure (no zenoh). Every message is a msgpack map with a version field ``v``; numpy arrays travel
as a map ``{"dtype": "<f8", "shape": [N, 6], "data": <bin>}`` (raw bytes, C order, little endian).

Decoding is done at the edge, in this order, each step refusing with a structured error that
names the offending field:

1. msgpack unpack with size limits (malformed bytes -> :class:`~rfm_server.frames.errors.InvalidMessageError`);
2. validation against the message's JSON Schema (draft 2020-12). The schemas are the single source
   of truth; they are compiled here into plain Python closures (``jsonschema`` takes about 200 us
   for a transform request, the compiled form about 5 us). The compiler knows a fixed subset of
   keywords and refuses any other at load time, and the tests check it agrees with ``jsonschema``;
3. conversion of array maps to numpy arrays (dtype whitelist, byte count = product(shape) *
   itemsize, batch size limit -> :class:`~rfm_server.frames.errors.LimitExceededError`);
4. refusal of NaN and infinities anywhere in the message.

>>> import numpy as np
>>> msg = {"v": 1, "target": "a", "source": "b", "t": 0.0, "states": np.zeros((2, 3))}
>>> out = decode(encode(msg), "transform_request")
>>> out["states"].shape
(2, 3)
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import threading
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import Any, Callable
from urllib.parse import urljoin

import msgpack
import numpy as np

from rfm_server.frames import errors
from rfm_server.frames.names import is_frame_name as _is_frame_name

__all__ = [
    "PROTOCOL_VERSION",
    "Limits",
    "SchemaSet",
    "schema_dir",
    "schemas",
    "encode",
    "decode",
    "unpack",
    "validate",
    "to_wire",
    "array_to_wire",
    "array_from_wire",
    "error_to_wire",
    "error_from_wire",
    "MESSAGE_NAMES",
    "CLIENT_ID_PATTERN",
    "is_client_id",
    "SESSION_PATTERN",
    "is_session",
    "peek_client_id",
    "peek_entry_count",
    "BatchEntry",
    "decode_update_batch",
    "metadata_depth",
    "check_finite",
]

PROTOCOL_VERSION = 1

#: every message schema shipped in ``schemas/`` (``common.json`` holds shared definitions).
MESSAGE_NAMES = (
    "frame_definition",
    "define_request",
    "define_reply",
    "frame_update",
    "frame_update_batch",
    "transform_request",
    "transform_reply",
    "path_request",
    "path_reply",
    "list_request",
    "list_reply",
    "intermediate_request",
    "intermediate_reply",
    "kinematics_request",
    "kinematics_reply",
    "status_request",
    "status_reply",
    "error_reply",
    "update_ack",
    "access_request",
    "access_reply",
    "sync_request",
    "sync_reply",
)

_WIRE_DTYPES = {"<f8": np.dtype("<f8"), "<f4": np.dtype("<f4")}
_F8 = np.dtype("<f8") if np.little_endian else None  # np.float64 in native order, for an identity test
#: arrays of at most this many values are copied into the message (``tobytes``), larger ones
#: are packed from a memoryview of the array
_SMALL_ARRAY = 512


@dataclass(frozen=True)
class Limits:
    """The server's bounds (a message or a request beyond one is refused with a
    :class:`~rfm_server.frames.errors.LimitExceededError` naming the limit and the
    ``rfm-server`` option that raises it; nothing is truncated).

    The decoding limits (message bytes, batch, strings, containers, nesting) apply to every
    message; the others are the :class:`~rfm_server.protocol.handlers.FrameService`'s.
    """

    #: largest message, bytes (``--max-message-bytes``).
    max_message_bytes: int = 256 * 1024 * 1024
    #: most rows (states or samples) in one array of a message, and the largest dimension of
    #: any array (``--max-batch``).
    max_batch: int = 2_000_000
    max_string_bytes: int = 1 << 20
    max_container_len: int = 1 << 20
    #: deepest nesting of a frame's metadata (a map holding a map is depth 2;
    #: ``--max-metadata-depth``). A whole message may nest :data:`MESSAGE_DEPTH_MARGIN` levels
    #: deeper (its own structure around the metadata) before decoding refuses it.
    max_metadata_depth: int = 32
    #: largest metadata of a frame, msgpack bytes (``--max-metadata-bytes``).
    max_metadata_bytes: int = 64 * 1024
    #: samples a sampled frame holds (``--max-samples``): the default ``max_samples`` of a
    #: frame defined without one, and the largest one accepted. The window slides: a frame at
    #: its cap drops its oldest sample for each new one, and the define reply's
    #: ``frame.motion.max_samples`` tells the owner the cap in force.
    max_samples: int = 10_000
    #: frames one client may own, intermediate frames included (``--max-frames-per-client``).
    max_frames_per_client: int = 10_000

    @property
    def max_depth(self) -> int:
        """The deepest nesting decoding accepts in any message."""
        return self.max_metadata_depth + MESSAGE_DEPTH_MARGIN


#: levels of nesting a message may add around a frame's metadata (frame_definition -> frame ->
#: metadata is 3; motions with edges add a few)
MESSAGE_DEPTH_MARGIN = 16


DEFAULT_LIMITS = Limits()


# --------------------------------------------------------------------------------------------
# errors


def _invalid(message: str, field: str | None = None) -> errors.FrameError:
    return errors.InvalidMessageError(message, field)


def _limit(message: str, field: str | None = None) -> errors.FrameError:
    return errors.LimitExceededError(message, field)


def error_to_wire(exc: BaseException, context: str = "request") -> dict[str, Any]:
    """The ``error_reply`` message for an exception; anything that is not a
    :class:`~rfm_server.frames.errors.FrameError` is reported as an
    :class:`~rfm_server.frames.errors.InternalError` (:func:`~rfm_server.frames.errors.as_frame_error`)."""
    err = errors.as_frame_error(exc, context)
    out: dict[str, Any] = {"v": PROTOCOL_VERSION, "code": int(err.code), "name": err.name, "message": str(err.message)}
    if err.field is not None:
        out["field"] = str(err.field)
    return out


def error_from_wire(payload: bytes | dict[str, Any]) -> errors.FrameError:
    """The core exception for an ``error_reply`` payload (bytes or decoded map).

    A payload that is not a well-formed error reply (e.g. zenoh's own ``b"Timeout"``) becomes a
    :class:`~rfm_server.frames.errors.RequestTimeoutError` naming what was received: it says
    nothing about the frames, only that no answer came.
    """
    if isinstance(payload, (bytes, bytearray, memoryview)):
        raw = bytes(payload)
        try:
            d = msgpack.unpackb(raw, raw=False)
        except (msgpack.UnpackException, ValueError):  # undecodable bytes: a transport-level error
            return errors.RequestTimeoutError(
                f"the service did not answer: {raw[:200].decode('utf-8', 'replace')!r}"
            )
    else:
        d = payload
    if not isinstance(d, dict) or not isinstance(d.get("code"), int):
        return errors.RequestTimeoutError(f"no error reply, but: {d!r:.200}")
    field = d.get("field")
    return errors.from_code(d["code"], str(d.get("message", "")), None if field is None else str(field))


# --------------------------------------------------------------------------------------------
# arrays


def array_to_wire(arr: np.ndarray) -> dict[str, Any]:
    """The wire map of a numeric array (float arrays keep float32/float64, others -> float64)."""
    a = arr if type(arr) is np.ndarray else np.asarray(arr)
    if a.dtype is _F8 and a.size <= _SMALL_ARRAY:
        # small float64 arrays (single states, 6x6 matrices): one copy is cheaper than a memoryview
        return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}
    if not (a.dtype is _F8 and a.flags.c_contiguous):  # the common case needs no conversion
        if a.dtype == np.float32:
            a = a.astype("<f4", copy=False)
        else:
            a = a.astype("<f8", copy=False)
        a = np.ascontiguousarray(a)
    # a memoryview, not a.tobytes(): msgpack packs it as bin without an intermediate copy
    # (for a (10000, 6) array: ~15 us instead of ~100-600 us)
    data = memoryview(a).cast("B") if a.size else b""
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": data}


def array_from_wire(
    d: dict[str, Any], field: str = "array", limits: Limits = DEFAULT_LIMITS
) -> np.ndarray:
    """The numpy array of a wire map; checks dtype, byte count, batch size and finiteness."""
    dtype = _WIRE_DTYPES.get(d.get("dtype"))  # type: ignore[arg-type]
    if dtype is None:
        raise _invalid(
            f"{field}.dtype is {d.get('dtype')!r}; expected one of {sorted(_WIRE_DTYPES)}",
            field + ".dtype",
        )
    shape = d.get("shape")
    data = d.get("data")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _invalid(f"{field}.data must be msgpack bin, got {type(data).__name__}", field + ".data")
    if (
        not isinstance(shape, list)
        or not 1 <= len(shape) <= 2
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
    ):
        raise _invalid(f"{field}.shape must be 1 or 2 non-negative integers, got {shape!r}", field + ".shape")
    if shape[0] > limits.max_batch:
        raise _limit(
            f"{field} has {shape[0]} rows; the server's limit is {limits.max_batch} (--max-batch)", field
        )
    if shape[-1] > limits.max_batch:
        raise _limit(
            f"{field} has a dimension of {shape[-1]}; the server's limit is {limits.max_batch} (--max-batch)",
            field + ".shape",
        )
    count = 1
    for n in shape:
        count *= n
    if count * dtype.itemsize != len(data):
        raise _invalid(
            f"{field}.data has {len(data)} bytes; shape {shape} of {dtype.str} needs "
            f"{count * dtype.itemsize}",
            field + ".data",
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    if count <= 64:
        # small arrays (single states, 6x6 matrices): the floats of a memoryview, no numpy calls
        finite = all(map(math.isfinite, memoryview(data).cast("B").cast(dtype.char))) if count else True
    else:
        finite = bool(np.isfinite(arr).all())
    if not finite:
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise _invalid(f"{field} holds a non-finite value at index {bad}", field)
    return arr


_PACK_1 = struct.Struct("<d").pack
_PACK_3 = struct.Struct("<3d").pack
_UNPACK_1 = struct.Struct("<d").unpack
_UNPACK_3 = struct.Struct("<3d").unpack
_PACK_1B = struct.Struct(">d").pack  # msgpack's float64: big-endian
_UNPACK_1B = struct.Struct(">d").unpack
_NUMBER_TYPES = (float, int, np.float64)  # (not bool: the general path decides what True means)


_ONE_ROW_SHAPES = ((3,), (1, 3))  # (the shapes of one position one_sample_bytes takes)


def one_sample_bytes(t: Any, position: Any) -> tuple[bytes, bytes] | None:
    """The float64 bytes of one sample, ``t`` one number and ``position`` three (a list or
    tuple of numbers, or a float64 array of shape (3,) or (1, 3)): what :func:`encode` writes as
    the data of ``t`` and ``position`` converted to float64 arrays of shapes (1,) and (1, 3),
    made without numpy calls. None for anything else (the general path then converts, or
    refuses, it)."""
    if type(t) not in _NUMBER_TYPES:
        return None
    tp = type(position)
    try:
        if tp is list or tp is tuple:
            if len(position) != 3:
                return None
            data = _PACK_3(*position)
        elif tp is np.ndarray and position.dtype is _F8 and position.shape in _ONE_ROW_SHAPES:
            data = position.tobytes()
        else:
            return None
        return _PACK_1(t), data
    except (struct.error, OverflowError, TypeError, ValueError):
        return None


class OneSampleUpdate:
    """The bytes of the ``frame_update`` messages of one frame, owner and session that carry one
    sample of a time and a position: ``{"v": 1, "name", "client_id", "session", "seq",
    "samples": {"t", "position"}, "sent"}`` (``sent`` only with ``sent=True``), in that order,
    as :func:`encode` writes them (the constant parts made by the same msgpack packer).

    :meth:`encode` joins the constant parts with a message's variable ones (no dict, no
    packer walk); :meth:`match` takes them out of a payload of that exact layout, checked as
    :func:`decode` would check the message, or gives None for any other payload (which
    :func:`decode` then decodes or refuses as usual): what a direct mirror receives from the
    owner it follows, read without building the message."""

    def __init__(self, name: str, client_id: str, session: str, sent: bool = True) -> None:
        for ok, field, value in ((_is_frame_name(name), "name", name), (is_client_id(client_id), "client_id", client_id),
                                 (is_session(session), "session", session)):
            if not ok:
                raise _invalid(f"frame_update: {field}: {value!r} is not allowed", field)
        self.name, self.client_id, self.session, self.sent = name, client_id, session, bool(sent)
        pk = msgpack.Packer(use_bin_type=True)
        head = pk.pack_map_header(7 if sent else 6)
        for k, v in (("v", 1), ("name", name), ("client_id", client_id), ("session", session)):
            head += pk.pack(k) + pk.pack(v)
        self._head = head + pk.pack("seq")

        def array_head(key: str, shape: list[int]) -> bytes:  # up to the bin's bytes themselves
            n = 8 * shape[-1]
            return (pk.pack(key) + pk.pack_map_header(3) + pk.pack("dtype") + pk.pack("<f8") + pk.pack("shape")
                    + pk.pack(shape) + pk.pack("data") + pk.pack(bytes(n))[:-n])

        self._mid_t = pk.pack("samples") + pk.pack_map_header(2) + array_head("t", [1])
        self._mid_p = array_head("position", [1, 3])
        self._tail = pk.pack("sent") + pk.pack(0.0)[:1] if sent else b""
        self._pack = pk.pack
        # match: for each width of seq (a fixint, or a uint marker and 1, 2, 4 or 8 bytes), so
        # for each payload length, a struct taking the payload apart, the places and values of
        # its constant parts, and the places of seq, the data of t and position, and sent
        rest = f"{len(self._mid_t)}s8s{len(self._mid_p)}s24s{len(self._tail)}s" + ("d" if sent else "")
        self._layouts: dict[int, tuple[Callable, Callable, tuple, Callable, bool]] = {}
        for marker, code in ((None, "B"), (0xCC, "B"), (0xCD, "H"), (0xCE, "I"), (0xCF, "Q")):
            st = struct.Struct(f">{len(self._head)}s" + ("B" if marker is not None else "") + code + rest)
            m = 0 if marker is None else 1  # fields before seq beyond the head
            consts = (self._head,) + (() if marker is None else (marker,)) + (self._mid_t, self._mid_p, self._tail)
            values = (1 + m, 3 + m, 5 + m) + ((7 + m,) if sent else ())
            self._layouts[st.size] = (st.unpack, itemgetter(0, *range(1, 1 + m), 2 + m, 4 + m, 6 + m), consts,
                                      itemgetter(*values), marker is None)

    def encode(self, seq: int, t_data: bytes, p_data: bytes, sent: float | None = None) -> bytes:
        """The message of sequence number ``seq`` (an int >= 0), one sample's float64 bytes
        (:func:`one_sample_bytes`) and, for a layout with ``sent``, the wall time ``sent``."""
        out = b"".join((self._head, self._pack(seq), self._mid_t, t_data, self._mid_p, p_data, self._tail))
        return out + _PACK_1B(sent) if self.sent else out

    def match(self, payload: bytes) -> tuple[int, float, bytes, bytes] | None:
        """``(seq, t, t_data, p_data)`` of a payload of this layout whose values :func:`decode`
        accepts (finite time and position, ``sent`` a finite number >= 0); None otherwise."""
        layout = self._layouts.get(len(payload))
        if layout is None:
            return None
        unpack, consts_of, consts, values_of, fixint = layout
        v = unpack(payload)
        if consts_of(v) != consts:
            return None
        if self.sent:
            seq, t_data, p_data, sent = values_of(v)
            if not (sent >= 0.0 and sent - sent == 0.0):  # (not NaN, not infinite)
                return None
        else:
            seq, t_data, p_data = values_of(v)
        if fixint and seq >= 0x80:  # (a byte of 0x80 or more there is no positive fixint)
            return None
        t = _UNPACK_1(t_data)[0]
        x, y, z = _UNPACK_3(p_data)
        if (t - t) + (x - x) + (y - y) + (z - z) != 0.0:  # (each is 0.0 but for a NaN or an infinity)
            return None
        return seq, t, t_data, p_data


_NOT_NUMPY = object()


def _numpy_to_wire(obj: Any) -> Any:
    """The wire form of a numpy array or scalar, or ``_NOT_NUMPY``."""
    if isinstance(obj, np.ndarray):
        return array_to_wire(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    return _NOT_NUMPY


def to_wire(obj: Any) -> Any:
    """A copy of ``obj`` with numpy arrays and scalars replaced by wire forms (for validation)."""
    if isinstance(obj, dict):
        return {k: to_wire(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_wire(v) for v in obj]
    out = _numpy_to_wire(obj)
    return obj if out is _NOT_NUMPY else out


def _default(obj: Any) -> Any:
    out = _numpy_to_wire(obj)
    if out is not _NOT_NUMPY:
        return out
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} on the RFM wire")


_TLS = threading.local()  # one msgpack Packer per thread (a Packer is not thread-safe)


def encode(msg: Any) -> bytes:
    """msgpack bytes of a message (numpy arrays become array maps)."""
    try:
        packer = _TLS.packer
    except AttributeError:
        packer = _TLS.packer = msgpack.Packer(default=_default, use_bin_type=True)
    return packer.pack(msg)


def unpack(payload: bytes | bytearray, limits: Limits = DEFAULT_LIMITS) -> Any:
    """msgpack decode with limits only (no schema); malformed bytes -> InvalidMessageError."""
    if len(payload) > limits.max_message_bytes:
        raise _limit(
            f"message of {len(payload)} bytes; the server's limit is {limits.max_message_bytes} (--max-message-bytes)",
            "<payload>",
        )
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=limits.max_message_bytes,
            max_str_len=limits.max_string_bytes,
            max_array_len=limits.max_container_len,
            max_map_len=limits.max_container_len,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        over = _over_limit(exc, limits)
        if over is not None:
            raise over from None
        raise _invalid(f"payload is not a valid msgpack message: {exc}", "<payload>") from None


_MSGPACK_LIMIT = re.compile(r"([0-9]+) exceeds max_(array|map|str|bin|ext)_len\(([0-9]+)\)")


def _over_limit(exc: BaseException, limits: Limits) -> errors.FrameError | None:
    """The LimitExceededError for msgpack's refusal of a container or string over a decoding
    limit (``N exceeds max_array_len(M)``), None for another error."""
    m = _MSGPACK_LIMIT.fullmatch(str(exc)) if isinstance(exc, ValueError) else None
    if m is None:
        return None
    n, kind = int(m.group(1)), m.group(2)
    if kind == "ext":
        return _invalid("payload holds a msgpack extension type; the RFM wire carries none", "<payload>")
    what, limit, per = {
        "array": (f"a list of {n} items", limits.max_container_len, "items in one list or map"),
        "map": (f"a map of {n} entries", limits.max_container_len, "items in one list or map"),
        "str": (f"a string of {n} bytes", limits.max_string_bytes, "bytes in one string"),
        "bin": (f"binary data of {n} bytes", limits.max_message_bytes, "bytes in a message (--max-message-bytes)"),
    }[kind]
    return _limit(f"payload holds {what}; the server's limit is {limit} {per}", "<payload>")


def _arrays_and_finite(obj: Any, path: str, limits: Limits) -> Any:
    """Convert array maps to numpy arrays and refuse non-finite floats, in place where possible.

    Iterative (an explicit stack), so no nesting can exhaust Python's recursion; a message
    nested deeper than ``limits.max_depth`` is refused with a ``LimitExceededError``.
    """
    root = [obj]
    # (container, key in it, path, depth) of every value still to visit
    stack: list[tuple[Any, Any, str, int]] = [(root, 0, path, 0)]
    max_depth = limits.max_depth
    while stack:
        holder, key, p, depth = stack.pop()
        v = holder[key]
        if isinstance(v, dict):
            if depth >= max_depth:
                raise _limit(f"{p or 'the message'} is nested more than {max_depth} levels deep; the server's "
                             f"limit is {max_depth} (--max-metadata-depth plus {MESSAGE_DEPTH_MARGIN})", p or None)
            if "data" in v and "dtype" in v and "shape" in v and len(v) == 3:
                holder[key] = array_from_wire(v, p or "array", limits)
                continue
            for k, x in v.items():
                if isinstance(x, float):
                    if not math.isfinite(x):
                        f = f"{p}.{k}" if p else k
                        raise _invalid(f"{f} is {x}; NaN and infinities are refused", f)
                elif isinstance(x, (dict, list)):
                    stack.append((v, k, f"{p}.{k}" if p else k, depth + 1))
        elif isinstance(v, list):
            if depth >= max_depth:
                raise _limit(f"{p or 'the message'} is nested more than {max_depth} levels deep; the server's "
                             f"limit is {max_depth} (--max-metadata-depth plus {MESSAGE_DEPTH_MARGIN})", p or None)
            if len(v) > limits.max_batch:
                raise _limit(f"{p} has {len(v)} items; the server's limit is {limits.max_batch} (--max-batch)", p)
            for i, x in enumerate(v):
                if isinstance(x, float):
                    if not math.isfinite(x):
                        raise _invalid(f"{p}[{i}] is {x}; NaN and infinities are refused", f"{p}[{i}]")
                elif isinstance(x, (dict, list)):
                    stack.append((v, i, f"{p}[{i}]", depth + 1))
    return root[0]


def metadata_depth(obj: Any) -> int:
    """The nesting depth of a metadata value (a scalar is 0, ``{}`` is 1, ``{"a": {}}`` is 2),
    computed without recursion."""
    deepest = 0
    stack = [(obj, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            deepest = max(deepest, d)
            stack.extend((x, d + 1) for x in v.values() if isinstance(x, (dict, list)))
        elif isinstance(v, (list, tuple)):
            deepest = max(deepest, d)
            stack.extend((x, d + 1) for x in v if isinstance(x, (dict, list, tuple)))
    return deepest


def check_finite(value: Any, field: str, what: str = "result") -> None:
    """Refuse a computed value (a float, an array, or a map or list of them) holding NaN or an
    infinity: a ``LimitExceededError`` naming ``field``, so no ``ok`` reply carries one.

    Raises
    ------
    LimitExceededError
        Some element of ``value`` is not finite (e.g. a conversion to another unit, or to
        float32 with ``keep_dtype``, overflowed).
    """
    stack = [(value, field)]
    while stack:
        v, f = stack.pop()
        if isinstance(v, np.ndarray):
            if v.dtype.kind in "fc" and not np.isfinite(v).all():
                bad = np.argwhere(~np.isfinite(v))[0].tolist()
                raise _limit(f"the {what} {f} overflows {v.dtype} (a non-finite value at index {bad}); "
                             "ask in a frame with larger units, or without keep_dtype", f)
        elif isinstance(v, float):
            if not math.isfinite(v):
                raise _limit(f"the {what} {f} overflows float64 ({v})", f)
        elif isinstance(v, dict):
            stack.extend((x, f"{f}.{k}") for k, x in v.items() if isinstance(x, (dict, list, float, np.ndarray)))
        elif isinstance(v, list):
            stack.extend((x, f"{f}[{i}]") for i, x in enumerate(v) if isinstance(x, (dict, list, float, np.ndarray)))


def check_transform_finite(tree: Any, target: str, source: str, t: float, T: Any, states: Any = None,
                           keep_dtype: bool = False) -> None:
    """Refuse a transform ``T`` (from ``tree.transform(target, source, t, ...)``), or the
    ``states`` it gave, holding NaN or an infinity: a ``LimitExceededError`` (code 13) naming
    the field (``offset``, ``matrix`` or ``states``) and the cause. The server and the mirrors
    call this same function, so they refuse the same answers with the same message.

    Causes, in the order they are told apart: a frame on the path whose motion has no finite
    state at that time (a degenerate definition: the frame is named, to be redefined); a
    composition of finite links that overflows (the path's unit conversions: ask in larger
    units); states too large for the target's units, or for float32 with ``keep_dtype``.
    """
    if states is not None:
        checks = [(states, "states", "transformed")]
    else:
        checks = [(T.offset, "offset", "transform"), (T.matrix, "matrix", "transform")]
    for v, f, what in checks:
        if v.dtype.kind not in "fc" or np.isfinite(v).all():
            continue
        bad = np.argwhere(~np.isfinite(v))[0].tolist()
        is_, overflows = ("are", "overflow") if f == "states" else ("is", "overflows")
        if not (np.isfinite(T.offset).all() and np.isfinite(T.matrix).all()):
            links = tree.nonfinite_links(target, source, t)
            if links:
                name, kind, parent, tl = links[0]
                raise _limit(
                    f"the {what} {f} {is_} not finite (a non-finite value at index {bad}): the motion of frame {name!r} "
                    f"({kind}) has no finite state at time {tl!r} of its parent {parent!r}, a degenerate definition "
                    "(values beyond float64 there); redefine that frame", f)
            raise _limit(
                f"the {what} {f} {overflows} float64 (a non-finite value at index {bad}): the motions on the path are "
                "finite at that time but composing them in these frames' units is not; ask in a frame with larger "
                "units", f)
        if keep_dtype and v.dtype != np.float64:
            raise _limit(f"the {what} {f} {overflows} {v.dtype} (a non-finite value at index {bad}); ask without "
                         "keep_dtype, or in a frame with larger units", f)
        raise _limit(f"the {what} {f} {overflows} {v.dtype} (a non-finite value at index {bad}): the states are too "
                     "large for the target frame's units; ask in a frame with larger units", f)


#: the client-id rule of ``schemas/common.json`` (``client_id``), as a Python regex
CLIENT_ID_PATTERN = r"^[A-Za-z0-9_.:-]+(?![\s\S])"
_CLIENT_ID_RE = re.compile(CLIENT_ID_PATTERN)
MAX_CLIENT_ID_LENGTH = 128


#: the session rule of ``schemas/common.json`` (``session``): 32 lowercase hex characters
SESSION_PATTERN = r"^[0-9a-f]{32}(?![\s\S])"
_SESSION_RE = re.compile(SESSION_PATTERN)


_SESSIONS_SEEN: set[str] = set()  # sessions that passed (each client sends its own, again and again)


def is_session(x: Any) -> bool:
    """True if ``x`` is a session id (32 lowercase hex characters, as ``uuid.uuid4().hex``)."""
    if type(x) is not str:
        return False
    if x in _SESSIONS_SEEN:
        return True
    if len(x) != 32 or _SESSION_RE.match(x) is None:
        return False
    if len(_SESSIONS_SEEN) < 4096:  # bounded: arbitrary input cannot grow it without limit
        _SESSIONS_SEEN.add(x)
    return True


def is_client_id(x: Any) -> bool:
    """True if ``x`` is a string that follows the client-id rule (one safe zenoh key chunk)."""
    return type(x) is str and 1 <= len(x) <= MAX_CLIENT_ID_LENGTH and _CLIENT_ID_RE.match(x) is not None


def peek_client_id(payload: bytes | bytearray | None, limits: Limits = DEFAULT_LIMITS) -> str | None:
    """The ``client_id`` of a message that may not decode, read defensively: the entries of the
    outer msgpack map are read one by one until ``client_id`` (what follows it, even garbage,
    is never read); None unless it is there and follows the client-id rule.

    Used to send the refusal of an undecodable or invalid update to its sender.
    """
    def read(u: msgpack.Unpacker) -> str | None:
        v = u.unpack()
        return v if is_client_id(v) else None
    return _peek_outer_entry(payload, limits, "client_id", read, None)


def peek_entry_count(payload: bytes | bytearray | None, limits: Limits = DEFAULT_LIMITS) -> int:
    """How many updates a ``frame_update_batch`` payload stands for in the acknowledgement counts,
    read defensively like :func:`peek_client_id`: the length of its outer map's ``updates`` list
    (1 if there is none, or the payload is damaged before it; at most ``limits.max_container_len``)."""
    return _peek_outer_entry(payload, limits, "updates", lambda u: max(1, u.read_array_header()), 1)


def _peek_outer_entry(payload: bytes | bytearray | None, limits: Limits, key: str,
                      read: Callable[[msgpack.Unpacker], Any], default: Any) -> Any:
    """``read`` applied to the unpacker at the value of ``key`` in the outer msgpack map of
    ``payload``, read defensively: entries are read one by one until ``key`` (what follows it is
    never read); ``default`` if the payload is empty, too long, not a map, has no ``key`` among
    its first 64 entries, or is broken before the value is read."""
    if not payload or len(payload) > limits.max_message_bytes:
        return default
    u = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=len(payload),
                         max_str_len=limits.max_string_bytes, max_bin_len=limits.max_message_bytes,
                         max_array_len=limits.max_container_len, max_map_len=limits.max_container_len,
                         max_ext_len=0)
    try:
        u.feed(payload)
        n = u.read_map_header()
        for _ in range(min(n, 64)):
            if u.unpack() == key:
                return read(u)
            u.skip()
    except (ValueError, TypeError, msgpack.UnpackException, msgpack.StackError):
        return default  # not a map, or broken before the value
    return default


_ENTRY_PLACEHOLDER = {"name": "x", "samples": {"t": [0.0], "position": [[0.0, 0.0, 0.0]]}}


@dataclass
class BatchEntry:
    """One entry of a decoded ``frame_update_batch``: its index in ``updates``, the entry (arrays
    converted) or None, and the refusal of that entry alone (field ``updates[<index>]...``) or None."""

    index: int
    entry: dict[str, Any] | None
    error: errors.FrameError | None = None


def decode_update_batch(payload: bytes | bytearray | None, limits: Limits = DEFAULT_LIMITS,
                        schema_set: "SchemaSet | None" = None) -> tuple[dict[str, Any], list[BatchEntry]]:
    """Decode a ``frame_update_batch``: the envelope, and each entry checked on its own.

    An entry that fails its schema (``frame_update_batch.json#/$defs/entry``) or holds a
    non-finite value is refused alone (its :class:`BatchEntry` carries the error, whose field
    starts with ``updates[<index>]``); the others are returned converted. The message is refused
    as a whole (the exception raised) if it does not unpack, is not a map with an ``updates``
    list, or its envelope (everything but the refused entries) fails the schema or holds a
    non-finite value.

    Returns
    -------
    (dict, list of BatchEntry)
        The message (its ``updates`` left as received) and one entry per item of ``updates``,
        in order.

    Raises
    ------
    InvalidMessageError, LimitExceededError
        The message as a whole is refused.
    """
    msg: Any = unpack(payload, limits) if payload else {"v": PROTOCOL_VERSION}
    ss = schema_set or schemas()
    fast = ss.fast.get("frame_update_batch")
    if fast is not None:
        out = fast(msg, limits)
        if out is not None:
            return out, [BatchEntry(i, e) for i, e in enumerate(out["updates"])]
    ups = msg.get("updates") if type(msg) is dict else None
    if type(ups) is not list or not ups or len(ups) > limits.max_batch:
        ss.check("frame_update_batch", msg)  # names what is wrong
        if type(ups) is list and not ups:  # (the schema's minItems names it; this whatever the schema)
            raise _invalid("frame_update_batch: updates: has 0 items; a batch carries at least one update", "updates")
        raise _limit(f"updates has {len(ups)} items; the server's limit is {limits.max_batch} (--max-batch)",
                     "updates")
    entry_check = ss.part("frame_update_batch", "/$defs/entry")
    entries: list[BatchEntry] = []
    good = []
    for i, e in enumerate(ups):
        at = f"updates[{i}]"
        err = entry_check(e)
        if err is not None:
            field = f"{at}.{_path_str(err[0])}" if err[0] else at
            name = e.get("name") if type(e) is dict and type(e.get("name")) is str else None
            what = f" (frame {name!r:.80})" if name is not None else ""
            entries.append(BatchEntry(i, None, _invalid(f"frame_update_batch: {field}{what}: {err[1]}", field)))
            continue
        entries.append(BatchEntry(i, e))
        good.append(e)
    # the envelope, with the entries that passed (or, if none did, one that always passes: an
    # envelope is checked whatever its entries, so nothing is bound or applied from a bad one)
    ss.check("frame_update_batch", {**msg, "updates": good or [_ENTRY_PLACEHOLDER]})
    for k, x in msg.items():
        if k != "updates" and type(x) is float and not math.isfinite(x):
            raise _invalid(f"{k} is {x}; NaN and infinities are refused", k)
    for be in entries:
        if be.entry is None:
            continue
        try:
            be.entry = _arrays_and_finite(be.entry, f"updates[{be.index}]", limits)
        except errors.FrameError as exc:
            name = be.entry.get("name")
            be.error = type(exc)(f"{exc.message} (frame {name!r:.80})", exc.field)
            be.entry = None
    return msg, entries


def decode(
    payload: bytes | bytearray | None,
    schema: str,
    limits: Limits = DEFAULT_LIMITS,
    schema_set: "SchemaSet | None" = None,
) -> dict[str, Any]:
    """Decode, validate against ``schemas/<schema>.json``, convert arrays, refuse non-finite.

    An empty payload is taken as ``{"v": 1}`` (a bare query), then validated like any other.
    """
    if not payload:
        msg: Any = {"v": PROTOCOL_VERSION}
    else:
        msg = unpack(payload, limits)
    ss = schema_set or schemas()
    fast = ss.fast.get(schema)
    if fast is not None:
        out = fast(msg, limits)
        if out is not None:
            return out
        # invalid (or a refusal to build): the general path finds and names the same error
    ss.check(schema, msg)
    return _arrays_and_finite(msg, "", limits)


def validate(msg: Any, schema: str, schema_set: "SchemaSet | None" = None) -> None:
    """Check a message (numpy arrays allowed) against its schema; raise InvalidMessageError."""
    (schema_set or schemas()).check(schema, to_wire(msg))


# --------------------------------------------------------------------------------------------
# schema compiler: a fixed subset of JSON Schema 2020-12 into closures
#
# A compiled check takes a value and returns None (valid) or (path, message), where path is the
# list of keys from the value down to the offending field, innermost first (built only on error).

_Err = "tuple[list[str | int], str] | None"
_Check = Callable[[Any], Any]

_ANNOTATIONS = frozenset(
    {"$schema", "$id", "$defs", "title", "description", "default", "examples", "$comment",
     "contentEncoding", "contentMediaType"}
)

_TYPE_TESTS: dict[str, Callable[[Any], bool]] = {
    "object": lambda x: type(x) is dict,
    "array": lambda x: type(x) is list,
    "string": lambda x: type(x) is str,
    "null": lambda x: x is None,
    "boolean": lambda x: type(x) is bool,
    "number": lambda x: type(x) is float or type(x) is int,
    "integer": lambda x: type(x) is int or (type(x) is float and x.is_integer()),
}


_JSON_TYPE_NAMES = ((type(None), "null"), (bool, "boolean"), (int, "integer"), (float, "number"),
                    (str, "string"), (list, "array"), (dict, "object"))


def _json_type(x: Any) -> str:
    """The JSON Schema type name of ``x`` (bool before int: a bool is an int in Python)."""
    for cls, name in _JSON_TYPE_NAMES:
        if isinstance(x, cls):
            return name
    return type(x).__name__


def _json_equal(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_json_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_json_equal(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def _is_num(x: Any) -> bool:
    return type(x) is float or type(x) is int


def _path_str(parts: list[str | int]) -> str:
    out = ""
    for k in reversed(parts):
        if isinstance(k, int):
            out += f"[{k}]"
        else:
            out = f"{out}.{k}" if out else str(k)
    return out


class SchemaSet:
    """All schemas of a folder, compiled; ``check(name, msg)`` raises InvalidMessageError."""

    def __init__(self, folder: str | os.PathLike[str] | None = None) -> None:
        self.folder = Path(folder) if folder is not None else schema_dir()
        self.documents: dict[str, dict[str, Any]] = {}
        self.by_name: dict[str, dict[str, Any]] = {}
        for p in sorted(self.folder.glob("*.json")):
            doc = json.loads(p.read_text(encoding="utf-8"))
            self.documents[doc["$id"]] = doc
            self.by_name[p.stem] = doc
        missing = [n for n in MESSAGE_NAMES if n not in self.by_name]
        if missing:
            raise FileNotFoundError(f"schemas missing from {self.folder}: {missing}")
        self._compiled: dict[tuple[str, str], _Check] = {}
        self._top: dict[str, _Check] = {}
        for name, doc in self.by_name.items():
            if name != "common":
                self._top[name] = self._compile_ref(doc["$id"], "")
        #: specialised decoders ``fn(msg, limits) -> converted msg | None`` of the hot messages,
        #: installed only when this folder's schemas are the ones they were written for
        self.fast: dict[str, Callable[[Any, Limits], Any]] = {}
        #: their exact validity tests (``is_valid`` of the same schema), for the tests
        self.fast_valid: dict[str, Callable[[Any], bool]] = {}
        if _fast_fingerprint(self.by_name) == _FAST_FINGERPRINT:
            self.fast.update(_FAST_DECODERS)
            self.fast_valid.update(_FAST_VALID)

    # public -----------------------------------------------------------------------------
    def check(self, name: str, msg: Any) -> None:
        fn = self._top.get(name)
        if fn is None:
            raise KeyError(f"no schema named {name!r} in {self.folder}")
        err = fn(msg)
        if err is not None:
            field = _path_str(err[0]) or "<message>"
            raise _invalid(f"{name}: {field}: {err[1]}", field)

    def is_valid(self, name: str, msg: Any) -> bool:
        return self._top[name](msg) is None

    def part(self, name: str, pointer: str) -> _Check:
        """The compiled check of a part of schema ``name`` (``pointer``, e.g. ``/$defs/entry``):
        ``fn(value)`` returns None (valid) or ``(path, message)``, path innermost first."""
        return self._compile_ref(self.by_name[name]["$id"], pointer)

    def registry(self) -> Any:
        """A ``referencing.Registry`` of the documents (for the ``jsonschema`` cross-check)."""
        from referencing import Registry, Resource

        return Registry().with_resources(
            (uri, Resource.from_contents(doc)) for uri, doc in self.documents.items()
        )

    # compiler ---------------------------------------------------------------------------
    def _compile_ref(self, base: str, pointer: str) -> _Check:
        key = (base, pointer)
        if key in self._compiled:
            return self._compiled[key]
        holder: list[_Check] = []

        def lazy(x: Any) -> Any:  # a recursive reference, resolved once compiled
            return holder[0](x)

        self._compiled[key] = lazy
        node: Any = self.documents[base]
        for part in [p for p in pointer.split("/") if p]:
            node = node[part.replace("~1", "/").replace("~0", "~")]
        fn = self._compile(node, base)
        holder.append(fn)
        self._compiled[key] = fn
        return fn

    def _compile(self, s: Any, base: str) -> _Check:  # noqa: C901 -- one branch per keyword
        if s is True:
            return lambda x: None
        if s is False:
            return lambda x: ([], "no value is allowed here")
        unknown = set(s) - _ANNOTATIONS - {
            "$ref", "type", "const", "enum", "properties", "required", "additionalProperties",
            "items", "minItems", "maxItems", "minLength", "maxLength", "pattern", "minimum",
            "maximum", "exclusiveMinimum", "exclusiveMaximum", "anyOf", "oneOf", "allOf", "if",
            "then", "else",
        }
        if unknown:
            raise ValueError(f"schema keyword(s) {sorted(unknown)} not supported by the RFM codec")
        checks: list[_Check] = []
        if "type" in s:
            types = s["type"] if isinstance(s["type"], list) else [s["type"]]
            tests = [_TYPE_TESTS[t] for t in types]
            want = " or ".join(types)
            if len(tests) == 1:
                t0 = tests[0]
                checks.append(lambda x, t0=t0, want=want: None if t0(x) else ([], f"expected {want}, got {_json_type(x)}"))
            else:
                checks.append(lambda x, tests=tests, want=want: None if any(t(x) for t in tests)
                              else ([], f"expected {want}, got {_json_type(x)}"))
        if "$ref" in s:
            doc, _, pointer = s["$ref"].partition("#")
            checks.append(self._compile_ref(urljoin(base, doc) if doc else base, pointer))
        if "const" in s:
            c = s["const"]
            if type(c) in (int, str):  # fast exact path; bools and floats take the general one
                checks.append(lambda x, c=c: None if (x == c and type(x) is not bool) or _json_equal(x, c)
                              else ([], f"must be {c!r}, got {x!r:.80}"))
            else:
                checks.append(lambda x, c=c: None if _json_equal(x, c) else ([], f"must be {c!r}, got {x!r:.80}"))
        if "enum" in s:
            e = s["enum"]
            if all(type(v) is str for v in e):
                es = frozenset(e)
                checks.append(lambda x, es=es, e=e: None if type(x) is str and x in es
                              else ([], f"must be one of {e!r}, got {x!r:.80}"))
            else:
                checks.append(lambda x, e=e: None if any(_json_equal(x, v) for v in e)
                              else ([], f"must be one of {e!r}, got {x!r:.80}"))
        for kw, op, word in (
            ("minimum", lambda a, b: a >= b, ">="),
            ("maximum", lambda a, b: a <= b, "<="),
            ("exclusiveMinimum", lambda a, b: a > b, ">"),
            ("exclusiveMaximum", lambda a, b: a < b, "<"),
        ):
            if kw in s:
                checks.append(lambda x, b=s[kw], op=op, word=word: None if not _is_num(x) or op(x, b)
                              else ([], f"must be {word} {b}, got {x}"))
        if "minLength" in s or "maxLength" in s or "pattern" in s:
            lo = s.get("minLength", 0)
            hi = s.get("maxLength")
            rx = _ecma_pattern(s["pattern"]) if "pattern" in s else None

            # strings that passed, remembered (frame names recur in every request): a set lookup
            # instead of the regex; bounded, so arbitrary input cannot grow it without limit
            passed: set[str] = set()

            def c_str(x: Any, lo: int = lo, hi: int | None = hi, rx: Any = rx, passed: set[str] = passed) -> Any:
                if type(x) is not str or x in passed:
                    return None
                if len(x) < lo or (hi is not None and len(x) > hi):
                    return ([], f"length {len(x)} outside [{lo}, {hi}]")
                if rx is not None and rx.search(x) is None:  # ECMA semantics: see _ecma_pattern
                    return ([], f"{x!r:.80} is not an allowed name (pattern {rx.pattern})")
                if len(passed) < 4096:
                    passed.add(x)
                return None

            checks.append(c_str)
        if "minItems" in s or "maxItems" in s:
            lo = s.get("minItems", 0)
            hi = s.get("maxItems")
            checks.append(lambda x, lo=lo, hi=hi: None
                          if type(x) is not list or (lo <= len(x) and (hi is None or len(x) <= hi))
                          else ([], f"has {len(x)} items; expected between {lo} and {hi}"))
        if "items" in s:
            item = self._compile(s["items"], base)

            def c_items(x: Any, item: _Check = item) -> Any:
                if type(x) is list:
                    for i, v in enumerate(x):
                        if (e := item(v)) is not None:
                            return _located(e, i)
                return None

            checks.append(c_items)
        if "required" in s:
            req = list(s["required"])

            def c_req(x: Any, req: list[str] = req) -> Any:
                if type(x) is not dict:
                    return None
                for k in req:
                    if k not in x:
                        return ([], f"missing required field {k!r}")
                return None

            checks.append(c_req)
        if "properties" in s or "additionalProperties" in s:
            props = {k: self._compile(v, base) for k, v in s.get("properties", {}).items()}
            addl = s.get("additionalProperties", True)
            forbid = addl is False
            addl_fn = None if addl is True or addl is False else self._compile(addl, base)

            def c_props(x: Any, props: dict[str, _Check] = props, addl_fn: Any = addl_fn, forbid: bool = forbid) -> Any:
                if type(x) is not dict:
                    return None
                for k, v in x.items():
                    fn = props.get(k, addl_fn)
                    if fn is None and forbid and k not in props:
                        return ([k], f"unknown field {k!r}")
                    if fn is not None and (e := fn(v)) is not None:
                        return _located(e, k)
                return None

            checks.append(c_props)
        if "allOf" in s:
            checks.extend(self._compile(x, base) for x in s["allOf"])
        if "anyOf" in s:
            subs = [self._compile(x, base) for x in s["anyOf"]]

            def c_any(x: Any, subs: list[_Check] = subs) -> Any:
                errs = []
                for f in subs:
                    e = f(x)
                    if e is None:
                        return None
                    errs.append(e)
                return _best(errs)

            checks.append(c_any)
        if "oneOf" in s:
            subs = [self._compile(x, base) for x in s["oneOf"]]

            def c_one(x: Any, subs: list[_Check] = subs) -> Any:
                errs = [f(x) for f in subs]
                ok = sum(e is None for e in errs)
                if ok == 1:
                    return None
                if ok > 1:
                    return ([], "matches more than one of the allowed forms")
                return _best(errs)

            checks.append(c_one)
        if "if" in s:
            cond = self._compile(s["if"], base)
            then = self._compile(s["then"], base) if "then" in s else None
            other = self._compile(s["else"], base) if "else" in s else None

            def c_if(x: Any, cond: _Check = cond, then: Any = then, other: Any = other) -> Any:
                f = then if cond(x) is None else other
                return None if f is None else f(x)

            checks.append(c_if)
        if not checks:
            return lambda x: None
        if len(checks) == 1:
            return checks[0]
        if len(checks) == 2:
            a, b = checks

            def c_two(x: Any, a: _Check = a, b: _Check = b) -> Any:
                e = a(x)
                return b(x) if e is None else e

            return c_two

        def c_all(x: Any, checks: tuple[_Check, ...] = tuple(checks)) -> Any:
            for f in checks:
                e = f(x)
                if e is not None:
                    return e
            return None

        return c_all


def _best(errs: list[Any]) -> Any:
    """The most specific error of failed alternatives: the deepest one, preferring those that
    got past their discriminating constant (``kind``, ``op``)."""
    if not errs:
        return ([], "does not match any allowed form")
    deep = [e for e in errs if not e[1].startswith("must be ")]
    pool = deep or errs
    best = max(pool, key=lambda e: len(e[0]))
    return (list(best[0]), best[1])


# --------------------------------------------------------------------------------------------
# specialised fast path of transform_request / transform_reply
#
# The same checks as the compiled schemas (exactly: tests/test_codec.py compares both with
# jsonschema), written out as one function per message, then the array conversion and
# finiteness checks of ``_arrays_and_finite``. Anything invalid or refused returns None before
# the message is changed, and ``decode`` then runs the general path, which raises the same
# error it always did (same field, same message, same order).

#: the schema keys whose meaning the fast path hard-codes (annotations are left out)
_FAST_SCHEMA_PARTS = (("transform_request", None), ("transform_reply", None),
                      ("common", "version"), ("common", "frame_name"), ("common", "time"),
                      ("common", "ndarray"),
                      ("frame_update", None), ("frame_definition", None), ("common", "client_id"),
                      ("common", "series"), ("common", "session"), ("common", "wall_time"), ("common", "term"),
                      ("frame_update_batch", None))
_FAST_FINGERPRINT = "578c578098b6bacf9fc612d129543096e78bd0ee574d0534866243df59815e84"


def _strip_annotations(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _strip_annotations(v) for k, v in x.items()
                if k not in ("title", "description", "$comment", "examples")}
    if isinstance(x, list):
        return [_strip_annotations(v) for v in x]
    return x


def _located(err: Any, key: Any) -> Any:
    """A nested check's error with ``key`` added to its path (innermost first)."""
    err[0].append(key)
    return err


def _ecma_pattern(pattern: str) -> re.Pattern[str]:
    """A JSON Schema (ECMA-262) pattern as a Python regex searched the same way: an unescaped
    ``$`` outside a character class is the end of the string (``\\Z``), not "before a trailing
    newline" as in Python."""
    out, i, in_class = [], 0, False
    while i < len(pattern):
        ch = pattern[i]
        if ch == "\\":
            out.append(pattern[i:i + 2])
            i += 2
            continue
        if ch == "[":
            in_class = True
        elif ch == "]":
            in_class = False
        out.append(r"\Z" if ch == "$" and not in_class else ch)
        i += 1
    return re.compile("".join(out))


def _fast_fingerprint(by_name: dict[str, dict[str, Any]]) -> str:
    import hashlib

    try:
        parts = [by_name[n] if d is None else by_name[n]["$defs"][d] for n, d in _FAST_SCHEMA_PARTS]
    except KeyError:
        return ""
    blob = json.dumps(_strip_annotations(parts), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _is_names(x: Any) -> bool:
    if type(x) is not list:
        return False
    for n in x:
        if not _is_frame_name(n):
            return False
    return True


def _is_json_int(x: Any) -> bool:  # JSON Schema "integer": 3 and 3.0, not True
    return type(x) is int or (type(x) is float and x.is_integer())


def _is_ndarray(a: Any) -> bool:
    if type(a) is not dict or len(a) != 3 or not _ND_KEYS <= a.keys():
        return False
    d = a["dtype"]
    if type(d) is not str or d not in _WIRE_DTYPES:
        return False
    shape = a["shape"]
    if type(shape) is not list or not 1 <= len(shape) <= 2:
        return False
    for n in shape:
        if not _is_json_int(n) or n < 0:
            return False
    return True


_ND_KEYS = frozenset(("dtype", "shape", "data"))
_REQ_REQUIRED = frozenset(("v", "target", "source", "t"))
_REQ_ALLOWED = _REQ_REQUIRED | {"states", "order", "want_matrix", "keep_dtype"}
_REP_REQUIRED = frozenset(("v", "target", "source", "t", "path", "stale"))
_REP_ALLOWED = _REP_REQUIRED | {"states", "matrix", "offset", "topology_version"}


def _valid_transform_header(m: Any, required: frozenset[str], allowed: frozenset[str]) -> bool:
    """The part shared by transform requests and replies: a map with exactly the allowed keys,
    ``v`` const 1 (1 and 1.0, not True), ``t`` a number, ``target`` and ``source`` frame names."""
    if type(m) is not dict:
        return False
    keys = m.keys()
    if not (required <= keys and keys <= allowed):
        return False
    v, t, a, b = m["v"], m["t"], m["target"], m["source"]
    return ((type(v) is int or type(v) is float) and v == 1 and (type(t) is float or type(t) is int)
            and _is_frame_name(a)
            and _is_frame_name(b))


def _valid_transform_request(m: Any) -> bool:
    if not _valid_transform_header(m, _REQ_REQUIRED, _REQ_ALLOWED):
        return False
    if len(m) > 4:
        if "states" in m and not _is_ndarray(m["states"]):
            return False
        if "order" in m:
            o = m["order"]
            if not ((type(o) is int or type(o) is float) and o in (1, 2, 3)):
                return False
        for k in ("want_matrix", "keep_dtype"):
            if k in m and type(m[k]) is not bool:
                return False
    return True


def _valid_transform_reply(m: Any) -> bool:
    if not (_valid_transform_header(m, _REP_REQUIRED, _REP_ALLOWED)
            and _is_names(m["path"]) and _is_names(m["stale"])):
        return False
    for k in ("states", "matrix", "offset"):
        if k in m and not _is_ndarray(m[k]):
            return False
    if "topology_version" in m:
        tv = m["topology_version"]
        if not _is_json_int(tv) or tv < 0:
            return False
    return True


def _fast_array(a: dict[str, Any], limits: Limits) -> np.ndarray | None:
    """``array_from_wire`` of a schema-valid array map, or None where it would refuse."""
    data = a["data"]
    if type(data) is not bytes:
        return None
    dtype = _WIRE_DTYPES[a["dtype"]]
    shape = a["shape"]
    n0 = shape[0]
    if type(n0) is not int:
        return None
    if len(shape) == 2:
        n1 = shape[1]
        if type(n1) is not int or n1 > limits.max_batch:
            return None
        count = n0 * n1
    else:
        count = n0
    if n0 > limits.max_batch or count * dtype.itemsize != len(data):
        return None
    arr = np.ndarray(shape, dtype, data)  # = np.frombuffer(data, dtype).reshape(shape), one call
    if count <= 64:
        if count and not all(map(math.isfinite, memoryview(data).cast(dtype.char))):
            return None
    elif not np.isfinite(arr).all():
        return None
    return arr


def _fast_transform_request(m: Any, limits: Limits) -> Any:
    if not _valid_transform_request(m):
        return None
    t = m["t"]
    if type(t) is float and not math.isfinite(t):
        return None
    s = m.get("states")
    if s is not None:
        arr = _fast_array(s, limits)
        if arr is None:
            return None
        m["states"] = arr
    return m


def _fast_transform_reply(m: Any, limits: Limits) -> Any:
    if not _valid_transform_reply(m):
        return None
    t = m["t"]
    if (type(t) is float and not math.isfinite(t)) or len(m["path"]) > limits.max_batch \
            or len(m["stale"]) > limits.max_batch:
        return None
    arrays = []
    for k in ("states", "matrix", "offset"):
        a = m.get(k)
        if a is not None:
            arr = _fast_array(a, limits)
            if arr is None:
                return None
            arrays.append((k, arr))
    for k, arr in arrays:
        m[k] = arr
    return m


# owners' sample updates and the server's ``updated`` events: the messages of every sample, so
# the publish-to-monitor path (docs/BENCHMARKS.md, "Publish-to-monitor latency"). Only their
# common form takes the fast path: samples as array maps (or null for the optional ones), no
# ``motion`` / ``frame`` / ``owner`` / ``global_frame``; anything else goes the general way.
# Revision 5 adds the wall times: ``sent`` (owner's publication) on both, ``received`` (server's)
# on events; each a number >= 0 (not a bool), finite (checked with the other top-level floats).
_SAMPLE_KEYS = frozenset(("t", "position", "velocity", "orientation", "angular_velocity"))
_SAMPLE_REQUIRED = frozenset(("t", "position"))
_UPD_REQUIRED = frozenset(("v", "name", "client_id", "samples"))
_UPD_ALLOWED = _UPD_REQUIRED | {"seq", "session", "sent"}
_EV_REQUIRED = frozenset(("v", "event", "name", "seq", "server_id"))
_EV_ALLOWED = _EV_REQUIRED | {"topology_version", "stale", "samples", "received", "sent", "prev", "last", "term"}
_EV_KINDS = frozenset(("snapshot", "defined", "redefined", "updated", "removed", "stale", "fresh"))


def _is_version(v: Any) -> bool:
    return (type(v) is int or type(v) is float) and v == 1


def _is_wall_time(x: Any) -> bool:  # common.json's wall_time: a number >= 0 (NaN fails, inf later)
    return (type(x) is float or type(x) is int) and x >= 0


def _has_keys(m: Any, required: frozenset[str], allowed: frozenset[str]) -> bool:
    """``m`` is a map holding every ``required`` key and no key outside ``allowed``."""
    return type(m) is dict and required <= m.keys() <= allowed


def _valid_samples(s: Any) -> bool:
    if not _has_keys(s, _SAMPLE_REQUIRED, _SAMPLE_KEYS):
        return False
    for k, a in s.items():
        if a is None:
            if k in _SAMPLE_REQUIRED:
                return False
        elif not _is_ndarray(a):
            return False
    return True


def _valid_seq_session(m: dict[str, Any]) -> bool:
    """The optional ``seq`` (a JSON integer, not negative) and ``session`` of an update's
    envelope, where present, are valid."""
    if "seq" in m:
        q = m["seq"]
        if not _is_json_int(q) or q < 0:
            return False
    return "session" not in m or is_session(m["session"])


def _valid_frame_update(m: Any) -> bool:
    if not _has_keys(m, _UPD_REQUIRED, _UPD_ALLOWED):
        return False
    if len(m) > 4:
        if not _valid_seq_session(m):
            return False
        if "sent" in m and not _is_wall_time(m["sent"]):
            return False
    return (_is_version(m["v"]) and _is_frame_name(m["name"]) and is_client_id(m["client_id"])
            and _valid_samples(m["samples"]))


def _valid_frame_event(m: Any) -> bool:
    if not _has_keys(m, _EV_REQUIRED, _EV_ALLOWED):
        return False
    q, e = m["seq"], m["event"]
    if not _is_json_int(q) or q < 0 or type(e) is not str or e not in _EV_KINDS:
        return False
    for k in ("topology_version", "prev", "last"):
        if k in m:
            x = m[k]
            if not _is_json_int(x) or x < 0:
                return False
    if "stale" in m and type(m["stale"]) is not bool:
        return False
    if "samples" in m and not _valid_samples(m["samples"]):
        return False
    if "received" in m and not _is_wall_time(m["received"]):
        return False
    if "sent" in m and not _is_wall_time(m["sent"]):
        return False
    if "term" in m:  # the primary's term (common.json's term: an integer >= 1)
        tm = m["term"]
        if not _is_json_int(tm) or tm < 1:
            return False
    return _is_version(m["v"]) and _is_frame_name(m["name"]) and type(m["server_id"]) is str


def _fast_arrays(s: dict[str, Any], limits: Limits) -> list[tuple[str, Any]] | None:
    """The sample arrays of ``s`` converted, as (key, array) pairs (None entries passed over);
    None where one would be refused by the general path."""
    arrays = []
    for k, a in s.items():
        if a is not None:
            arr = _fast_array(a, limits)
            if arr is None:
                return None
            arrays.append((k, arr))
    return arrays


def _fast_samples(m: dict[str, Any], limits: Limits) -> Any:
    """Convert the (valid) sample arrays of ``m``; None where the general path would refuse."""
    s = m.get("samples")
    if s is None:
        return m
    arrays = _fast_arrays(s, limits)
    if arrays is None:
        return None
    for v in m.values():
        if type(v) is float and not math.isfinite(v):
            return None
    for k, arr in arrays:
        s[k] = arr
    return m


def _fast_frame_update(m: Any, limits: Limits) -> Any:
    return _fast_samples(m, limits) if _valid_frame_update(m) else None


_ONE_SAMPLE_KEYS = frozenset(("t", "position"))


def _one_row(a: Any, shape: list[int], nbytes: int) -> bytes | None:
    """The data bytes of the wire array ``a`` if it is float64 of exactly ``shape``, else None."""
    if type(a) is not dict or len(a) != 3 or a.get("dtype") != "<f8":
        return None
    sh, data = a.get("shape"), a.get("data")
    if type(sh) is not list or len(sh) != len(shape) or type(data) is not bytes or len(data) != nbytes:
        return None
    for n, want in zip(sh, shape):
        if type(n) is not int or n != want:
            return None
    return data


def decode_one_sample_update(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> tuple[dict[str, Any], float, bytes, bytes] | None:
    """A ``frame_update`` carrying one sample of ``t`` and ``position`` alone (what
    ``RfmClient.update`` sends for one sample), decoded and checked as :func:`decode` would
    accept it, without numpy: ``(msg, t, t_data, position_data)``, the message with its
    ``samples`` left in wire form and the samples' float64 bytes. None for anything else,
    valid or not (:func:`decode` then converts or refuses it)."""
    try:
        m = unpack(payload, limits)
    except errors.FrameError:  # malformed or over a limit: decode() names what is wrong
        return None
    if not _has_keys(m, _UPD_REQUIRED, _UPD_ALLOWED):
        return None
    s = m["samples"]
    if type(s) is not dict or s.keys() != _ONE_SAMPLE_KEYS:
        return None
    td = _one_row(s["t"], [1], 8)
    pd = _one_row(s["position"], [1, 3], 24)
    if td is None or pd is None:
        return None
    t = _UNPACK_1(td)[0]
    if not (math.isfinite(t) and all(map(math.isfinite, _UNPACK_3(pd)))):
        return None
    if len(m) > 4 and not _valid_envelope_extras(m):
        return None
    if not (_is_version(m["v"]) and _is_frame_name(m["name"]) and is_client_id(m["client_id"])):
        return None
    return m, t, td, pd


def _valid_envelope_extras(m: dict[str, Any]) -> bool:
    """The optional ``seq``, ``session`` and ``sent`` of an update's envelope, where present,
    are valid, ``sent`` finite (as the general path's finiteness check wants it)."""
    if not _valid_seq_session(m):
        return False
    if "sent" in m:
        x = m["sent"]
        return _is_wall_time(x) and not (type(x) is float and not math.isfinite(x))
    return True


def _fast_frame_event(m: Any, limits: Limits) -> Any:
    return _fast_samples(m, limits) if _valid_frame_event(m) else None


_BATCH_REQUIRED = frozenset(("v", "client_id", "updates"))
_BATCH_ALLOWED = _BATCH_REQUIRED | {"seq", "session", "sent"}
_ENTRY_KEYS = frozenset(("name", "samples"))
_BATCH_MAX_ITEMS = 65536  # frame_update_batch.json's updates.maxItems


def _fast_frame_update_batch(m: Any, limits: Limits) -> Any:
    """A batch whose every entry is a frame name with sample arrays (the common form); None for
    anything else, which the general path (:func:`decode_update_batch`) takes entry by entry."""
    if not _has_keys(m, _BATCH_REQUIRED, _BATCH_ALLOWED):
        return None
    ups = m["updates"]
    if type(ups) is not list or not 1 <= len(ups) <= min(_BATCH_MAX_ITEMS, limits.max_batch):
        return None
    if len(m) > 3 and not _valid_envelope_extras(m):
        return None
    if not (_is_version(m["v"]) and is_client_id(m["client_id"])):
        return None
    converted = []
    for e in ups:
        if type(e) is not dict or e.keys() != _ENTRY_KEYS or not _is_frame_name(e["name"]):
            return None
        s = e["samples"]
        if not _valid_samples(s):
            return None
        arrays = _fast_arrays(s, limits)
        if arrays is None:
            return None
        converted.append((s, arrays))
    for s, arrays in converted:
        for k, arr in arrays:
            s[k] = arr
    return m


_FAST_DECODERS: dict[str, Callable[[Any, Limits], Any]] = {
    "transform_request": _fast_transform_request,
    "transform_reply": _fast_transform_reply,
    "frame_update": _fast_frame_update,
    "frame_update_batch": _fast_frame_update_batch,
    "frame_definition": _fast_frame_event,
}
_FAST_VALID: dict[str, Callable[[Any], bool]] = {
    "transform_request": _valid_transform_request,
    "transform_reply": _valid_transform_reply,
}
# (the sample messages' validators above are partial -- False also for valid messages outside
# the common form -- so they are not exact validators, only the fast decoders' gate)


# --------------------------------------------------------------------------------------------
# schema folder


def schema_dir() -> Path:
    """The folder of the schemas: ``$RFM_SCHEMA_DIR``, else the repository's ``schemas/``, else
    the copy installed inside the package (``rfm_server/schemas``)."""
    env = os.environ.get("RFM_SCHEMA_DIR")
    if env:
        return Path(env)
    package = Path(__file__).resolve().parent.parent  # rfm_server/
    for cand in (package.parent / "schemas", package / "schemas"):
        if (cand / "common.json").is_file():
            return cand
    raise FileNotFoundError(f"no schemas/ folder beside {package} (set RFM_SCHEMA_DIR)")


_SCHEMAS: SchemaSet | None = None


def schemas() -> SchemaSet:
    """The process-wide compiled schema set (loaded on first use)."""
    global _SCHEMAS
    if _SCHEMAS is None:
        _SCHEMAS = SchemaSet()
    return _SCHEMAS
