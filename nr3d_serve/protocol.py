"""The nr3d wire protocol, version 1 (docs/protocol.md): frames in, action chunks out, errors, joint states.

One message is::

    b"NR3D" | version u8 | kind u8 | reserved u16 (0) | header_len u32 LE | header (UTF-8 JSON) | payload

The JSON header names each binary blob of the payload by offset and length (relative to the payload's start).
numpy only, so the service and the robot-side clients share it, and a C++ or zenoh-pico peer can speak it with
a JSON parser and memcpy. Decoding validates everything and raises :class:`ProtocolError` with the reason.
"""

from __future__ import annotations

import json
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nr3d_serve.errors import ProtocolError
from nr3d_serve.spec import ActionChunk

MAGIC = b"NR3D"
VERSION = 1
KIND_FRAME = 1
KIND_ACTIONS = 2
KIND_ERROR = 3
KIND_JOINTS = 4
_KIND_NAMES = {KIND_FRAME: "frame", KIND_ACTIONS: "actions", KIND_ERROR: "error", KIND_JOINTS: "joints"}
_PREFIX = struct.Struct("<4sBBHI")  # magic, version, kind, reserved, header_len
IMAGE_ENCODINGS = ("jpeg", "png", "rgb8")
MAX_HEADER_BYTES = 1 << 20


def now_ns() -> int:
    """Wall-clock time in Unix nanoseconds: the protocol's timestamps are comparable across hosts with NTP."""
    return time.time_ns()


@dataclass
class EncodedImage:
    """One camera's image as sent: ``data`` is JPEG or PNG bytes, or packed RGB8 rows for ``rgb8``."""

    camera: str
    encoding: str
    data: bytes
    height: int = 0
    width: int = 0


@dataclass
class FrameMessage:
    """A robot's observation at one instant, on ``nr3d/<robot>/frame`` or as the payload of an ``act`` query."""

    robot_id: str
    seq: int
    stamp_ns: int
    images: list[EncodedImage]
    state: np.ndarray
    intrinsics: dict[str, np.ndarray] | None = None
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class ErrorMessage:
    """A refusal: ``code`` is machine-readable (``bad_request``, ``stale``, ``unavailable``, ``internal``)."""

    code: str
    message: str
    seq: int | None = None
    robot_id: str = ""


def _pack(kind: int, header: dict[str, Any], blobs: list[bytes]) -> bytes:
    offset = 0
    entries = []
    for b in blobs:
        entries.append({"offset": offset, "length": len(b)})
        offset += len(b)
    header = dict(header, blobs=entries)
    hbytes = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return b"".join([_PREFIX.pack(MAGIC, VERSION, kind, 0, len(hbytes)), hbytes, *blobs])


def _unpack(buf: bytes | bytearray | memoryview) -> tuple[int, dict[str, Any], list[memoryview]]:
    mv = memoryview(buf).cast("B") if not isinstance(buf, memoryview) else buf.cast("B")
    if len(mv) < _PREFIX.size:
        raise ProtocolError(f"message too short: {len(mv)} bytes, need at least {_PREFIX.size}")
    magic, version, kind, _reserved, hlen = _PREFIX.unpack_from(mv, 0)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {bytes(magic)!r}: expected {MAGIC!r} (is this an nr3d message?)")
    if version != VERSION:
        raise ProtocolError(f"protocol version {version} not supported; this peer speaks version {VERSION}")
    if kind not in _KIND_NAMES:
        raise ProtocolError(f"unknown message kind {kind}; expected one of {sorted(_KIND_NAMES)}")
    if hlen > MAX_HEADER_BYTES or _PREFIX.size + hlen > len(mv):
        raise ProtocolError(f"header length {hlen} exceeds the message ({len(mv) - _PREFIX.size} bytes left)")
    header = loads_json(bytes(mv[_PREFIX.size : _PREFIX.size + hlen]), "header")
    if not isinstance(header, dict):
        raise ProtocolError("header must be a JSON object")
    payload = mv[_PREFIX.size + hlen :]
    blobs = []
    entries = header.get("blobs", [])
    if not isinstance(entries, list):
        raise ProtocolError("header 'blobs' must be a list")
    for i, e in enumerate(entries):
        off, ln = _int(e, "offset", f"blobs[{i}]"), _int(e, "length", f"blobs[{i}]")
        if off < 0 or ln < 0 or off + ln > len(payload):
            raise ProtocolError(
                f"blobs[{i}] (offset {off}, length {ln}) lies outside the {len(payload)}-byte payload"
            )
        blobs.append(payload[off : off + ln])
    return kind, header, blobs


def loads_json(data: bytes, where: str) -> Any:
    """UTF-8 JSON -> a Python value; anything json refuses (syntax, nesting too deep for the parser, an
    integer literal over Python's digit limit) becomes a ProtocolError naming ``where``."""
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:  # JSONDecodeError and the int digit limit are ValueErrors
        raise ProtocolError(f"{where} is not valid JSON (UTF-8): {str(e)[:200]}") from e
    except RecursionError as e:
        raise ProtocolError(f"{where} is not usable JSON: nested too deeply") from e


INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def _int(d: Any, key: str, where: str) -> int:
    if not isinstance(d, dict) or key not in d:
        raise ProtocolError(f"{where}: missing '{key}'")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"{where}.{key} must be an integer, got {v!r}")
    return v


def _i64(v: Any, where: str) -> int:
    """A sequence number or timestamp: an integer that fits a signed 64-bit field (what a C++ peer reads)."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ProtocolError(f"{where} must be an integer, got {v!r}")
    v = int(v)
    if not INT64_MIN <= v <= INT64_MAX:
        raise ProtocolError(f"{where} must fit a signed 64-bit integer, got {v}")
    return v


def _int64(d: Any, key: str, where: str) -> int:
    return _i64(_int(d, key, where), f"{where}.{key}")


_F32_MAX = float(np.finfo(np.float32).max)


def _finite_floats(v: Any, where: str, length: int | None = None) -> np.ndarray:
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ProtocolError(f"{where} must be a list of numbers")
    if length is not None and len(v) != length:
        raise ProtocolError(f"{where} must have {length} numbers, got {len(v)}")
    return as_float32(v, where, ProtocolError)


def as_float32(v: Any, where: str, error: type[Exception]) -> np.ndarray:
    """Numbers -> float32, refusing NaN, infinities and values beyond float32's range (which the cast would
    turn into infinities after a float64 check had passed) with ``error`` naming ``where``."""
    try:
        with np.errstate(over="ignore"):
            arr = np.asarray(v, dtype=np.float64).astype(np.float32)
    except OverflowError as e:  # an integer too large for a float64
        raise error(f"{where} contains a number beyond float32's range (|x| <= {_F32_MAX:.3g})") from e
    if not np.all(np.isfinite(arr)):
        raise error(
            f"{where} contains NaN or infinite values, or numbers beyond float32's range (|x| <= {_F32_MAX:.3g})"
        )
    return arr


def _opt_int(d: dict[str, Any], key: str, where: str) -> int:
    """An optional non-negative integer field (absent or null = 0)."""
    v = d.get(key)
    if v is None:
        return 0
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ProtocolError(f"{where}.{key} must be a non-negative integer, got {str(v)[:40]!r}")
    return v


def _floats_list(a: np.ndarray, where: str) -> list[float]:
    a = np.asarray(a, dtype=np.float64).ravel()
    if not np.all(np.isfinite(a)):
        raise ProtocolError(f"{where} contains NaN or infinite values")
    return [float(x) for x in a]


def _kind_check(kind: int, expected: int) -> None:
    if kind != expected:
        raise ProtocolError(f"expected a {_KIND_NAMES[expected]} message, got a {_KIND_NAMES[kind]} message")


# --- frames ------------------------------------------------------------------------------------------------


def encode_frame(msg: FrameMessage) -> bytes:
    """Serialise a frame; refuses non-finite state or intrinsics rather than sending garbage."""
    images = []
    for i, im in enumerate(msg.images):
        if im.encoding not in IMAGE_ENCODINGS:
            raise ProtocolError(
                f"image {im.camera!r}: unknown encoding {im.encoding!r}; expected {IMAGE_ENCODINGS}"
            )
        images.append(
            {"camera": im.camera, "encoding": im.encoding, "height": im.height, "width": im.width, "blob": i}
        )
    header: dict[str, Any] = {
        "type": "frame",
        "robot_id": msg.robot_id,
        "seq": _i64(msg.seq, "frame.seq"),
        "stamp_ns": _stamp(msg.stamp_ns),
        "state": _floats_list(msg.state, "state"),
        "images": images,
    }
    if msg.intrinsics is not None:
        header["intrinsics"] = {k: _floats_list(v, f"intrinsics[{k!r}]") for k, v in msg.intrinsics.items()}
    if msg.meta:
        header["meta"] = msg.meta
    return _pack(KIND_FRAME, header, [im.data for im in msg.images])


def _stamp(stamp_ns: Any) -> int:
    v = _i64(stamp_ns, "frame.stamp_ns")
    if v < 0:
        raise ProtocolError(
            f"frame 'stamp_ns' must be >= 0 (capture time, ns since the Unix epoch; 0 = unstamped), got {v}"
        )
    return v


def decode_frame(buf: bytes | bytearray | memoryview) -> FrameMessage:
    kind, h, blobs = _unpack(buf)
    _kind_check(kind, KIND_FRAME)
    robot_id = h.get("robot_id", "")
    if not isinstance(robot_id, str):
        raise ProtocolError("robot_id must be a string")
    seq, stamp = _int64(h, "seq", "frame"), _stamp(_int64(h, "stamp_ns", "frame"))
    state = _finite_floats(h.get("state"), "state")
    ims = h.get("images")
    if not isinstance(ims, list) or not ims:
        raise ProtocolError("frame must carry a non-empty 'images' list")
    if len(ims) > len(blobs):  # each image has a blob of its own: refused before anything is copied
        raise ProtocolError(
            f"frame lists {len(ims)} images but carries {len(blobs)} blobs; expected one blob per image"
        )
    images = []
    used: set[int] = set()
    for i, e in enumerate(ims):
        if not isinstance(e, dict) or not isinstance(e.get("camera"), str):
            raise ProtocolError(f"images[{i}] must be an object with a 'camera' name")
        enc = e.get("encoding")
        if enc not in IMAGE_ENCODINGS:
            raise ProtocolError(
                f"images[{i}] ({e['camera']!r}): unknown encoding {enc!r}; expected {IMAGE_ENCODINGS}"
            )
        b = _int(e, "blob", f"images[{i}]")
        if not 0 <= b < len(blobs):
            raise ProtocolError(f"images[{i}] refers to blob {b}, but the message has {len(blobs)}")
        if b in used:
            raise ProtocolError(
                f"images[{i}] refers to blob {b}, which an earlier image uses; expected one blob per image"
            )
        used.add(b)
        hh, ww = _opt_int(e, "height", f"images[{i}]"), _opt_int(e, "width", f"images[{i}]")
        if enc == "rgb8" and (hh <= 0 or ww <= 0 or hh * ww * 3 != len(blobs[b])):
            raise ProtocolError(
                f"images[{i}] ({e['camera']!r}): rgb8 needs height*width*3 = {hh * ww * 3} bytes, got {len(blobs[b])}"
            )
        images.append(EncodedImage(e["camera"], enc, bytes(blobs[b]), hh, ww))
    intr = None
    if h.get("intrinsics") is not None:
        if not isinstance(h["intrinsics"], dict):
            raise ProtocolError("intrinsics must be an object camera -> 9 numbers (row-major 3x3)")
        intr = {
            str(k): _finite_floats(v, f"intrinsics[{k!r}]", 9).reshape(3, 3)
            for k, v in h["intrinsics"].items()
        }
    meta = h.get("meta", {})
    return FrameMessage(robot_id, seq, stamp, images, state, intr, meta if isinstance(meta, dict) else {})


# --- actions -----------------------------------------------------------------------------------------------


def encode_actions(chunk: ActionChunk, robot_id: str = "", sent_stamp_ns: int | None = None) -> bytes:
    a = np.ascontiguousarray(chunk.actions, dtype="<f4")
    if a.ndim != 2:
        raise ProtocolError(f"action chunk must be 2-D (chunk, action_dim), got shape {a.shape}")
    header = {
        "type": "actions",
        "robot_id": robot_id,
        "seq": _i64(chunk.seq, "actions.seq"),
        "frame_stamp_ns": _i64(chunk.frame_stamp_ns, "actions.frame_stamp_ns"),
        "sent_stamp_ns": _i64(now_ns() if sent_stamp_ns is None else sent_stamp_ns, "actions.sent_stamp_ns"),
        "names": list(chunk.names),
        "shape": list(a.shape),
        "dtype": "float32-le",
        "model_id": chunk.model_id,
        "timing_ms": {k: float(v) for k, v in chunk.timing_ms.items()},
    }
    return _pack(KIND_ACTIONS, header, [a.tobytes()])


def decode_actions(buf: bytes | bytearray | memoryview) -> tuple[ActionChunk, dict[str, Any]]:
    """Returns the chunk and the raw header (for ``robot_id`` and ``sent_stamp_ns``)."""
    kind, h, blobs = _unpack(buf)
    if kind == KIND_ERROR:
        err = _error_from_header(h)
        raise ProtocolError(f"peer answered with an error ({err.code}): {err.message}")
    _kind_check(kind, KIND_ACTIONS)
    shape = h.get("shape")
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(x, int) and x > 0 for x in shape)):
        raise ProtocolError(f"actions 'shape' must be [chunk, action_dim] positive integers, got {shape!r}")
    if h.get("dtype") != "float32-le":
        raise ProtocolError(f"actions dtype {h.get('dtype')!r} not supported; expected 'float32-le'")
    if len(blobs) != 1 or len(blobs[0]) != shape[0] * shape[1] * 4:
        raise ProtocolError(f"actions payload must be {shape[0] * shape[1] * 4} bytes for shape {shape}")
    names = h.get("names")
    if not isinstance(names, list) or len(names) != shape[1]:
        raise ProtocolError(f"actions 'names' must list {shape[1]} names")
    arr = np.frombuffer(bytes(blobs[0]), dtype="<f4").reshape(shape).astype(np.float32)
    if not np.all(np.isfinite(arr)):
        raise ProtocolError("action chunk contains NaN or infinite values")
    timing = _timing(h.get("timing_ms", {}))
    chunk = ActionChunk(
        actions=arr,
        names=tuple(str(n) for n in names),
        seq=_int64(h, "seq", "actions"),
        frame_stamp_ns=_int64(h, "frame_stamp_ns", "actions"),
        model_id=str(h.get("model_id", "")),
        timing_ms=timing,
    )
    return chunk, h


def _timing(t: Any) -> dict[str, float]:
    """An actions message's ``timing_ms``: an object of finite milliseconds (absent or null: none)."""
    if t is None:
        return {}
    if not isinstance(t, dict):
        raise ProtocolError(
            f"actions 'timing_ms' must be an object of stage -> milliseconds, got {repr(t)[:120]}"
        )
    bad = {
        k: v
        for k, v in t.items()
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
    }
    if bad:
        raise ProtocolError(
            f"actions 'timing_ms' values must be finite numbers (milliseconds), got {repr(bad)[:120]}"
        )
    return {str(k): float(v) for k, v in t.items()}


# --- errors ------------------------------------------------------------------------------------------------


def encode_error(err: ErrorMessage) -> bytes:
    header = {"type": "error", "code": err.code, "message": err.message, "robot_id": err.robot_id}
    if _usable_seq(err.seq):  # an error always gets through: an unusable seq is left out, not refused
        header["seq"] = int(err.seq)  # type: ignore[arg-type]
    return _pack(KIND_ERROR, header, [])


def _usable_seq(seq: Any) -> bool:
    """Whether ``seq`` passes the int64 rule of every other seq (``_i64``)."""
    try:
        _i64(seq, "seq")
    except ProtocolError:
        return False
    return True


def _error_from_header(h: dict[str, Any]) -> ErrorMessage:
    seq = h.get("seq")
    return ErrorMessage(
        code=str(h.get("code", "unknown")),
        message=str(h.get("message", "")),
        seq=seq if _usable_seq(seq) else None,
        robot_id=str(h.get("robot_id", "")),
    )


def decode_error(buf: bytes | bytearray | memoryview) -> ErrorMessage:
    kind, h, _ = _unpack(buf)
    _kind_check(kind, KIND_ERROR)
    return _error_from_header(h)


# --- joints (arm state from the bridge, joint targets to it) ---------------------------------------------


@dataclass
class JointsMessage:
    """Joint positions (rad, gripper in its own units), optional velocities and efforts, and a status word.

    Sent by the bridge on ``nr3d/<robot>/state`` (measured) and by the executor on ``nr3d/<robot>/target``.
    """

    robot_id: str
    stamp_ns: int
    names: tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray | None = None
    efforts: np.ndarray | None = None
    status: str = "ok"
    seq: int = 0


def encode_joints(msg: JointsMessage) -> bytes:
    n = len(msg.names)
    header: dict[str, Any] = {
        "type": "joints",
        "robot_id": msg.robot_id,
        "stamp_ns": _i64(msg.stamp_ns, "joints.stamp_ns"),
        "seq": _i64(msg.seq, "joints.seq"),
        "names": list(msg.names),
        "positions": _floats_list(msg.positions, "positions"),
        "status": msg.status,
    }
    if len(header["positions"]) != n:
        raise ProtocolError(f"joints: {n} names but {len(header['positions'])} positions")
    for key in ("velocities", "efforts"):
        v = getattr(msg, key)
        if v is not None:
            header[key] = _floats_list(v, key)
            if len(header[key]) != n:
                raise ProtocolError(f"joints: {n} names but {len(header[key])} {key}")
    return _pack(KIND_JOINTS, header, [])


def decode_joints(buf: bytes | bytearray | memoryview) -> JointsMessage:
    kind, h, _ = _unpack(buf)
    _kind_check(kind, KIND_JOINTS)
    names = h.get("names")
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names) or not names:
        raise ProtocolError("joints 'names' must be a non-empty list of strings")
    n = len(names)
    pos = _finite_floats(h.get("positions"), "positions", n)
    vel = _finite_floats(h["velocities"], "velocities", n) if h.get("velocities") is not None else None
    eff = _finite_floats(h["efforts"], "efforts", n) if h.get("efforts") is not None else None
    return JointsMessage(
        robot_id=str(h.get("robot_id", "")),
        stamp_ns=_int64(h, "stamp_ns", "joints"),
        names=tuple(names),
        positions=pos,
        velocities=vel,
        efforts=eff,
        status=str(h.get("status", "ok")),
        seq=_int64(h, "seq", "joints") if "seq" in h else 0,
    )


def message_kind(buf: bytes | bytearray | memoryview) -> str:
    """'frame', 'actions' or 'error' (validates the prefix only)."""
    mv = memoryview(buf)
    if len(mv) < _PREFIX.size or bytes(mv[:4]) != MAGIC:
        raise ProtocolError("not an nr3d message (bad magic or too short)")
    kind = mv[5]
    if kind not in _KIND_NAMES:
        raise ProtocolError(f"unknown message kind {kind}")
    return _KIND_NAMES[kind]


def age_ms(stamp_ns: int, now: int | None = None) -> float:
    """How old a timestamp is, in milliseconds (negative when the sender's clock runs ahead)."""
    return ((now_ns() if now is None else now) - stamp_ns) / 1e6


__all__ = [
    "IMAGE_ENCODINGS",
    "EncodedImage",
    "ErrorMessage",
    "FrameMessage",
    "JointsMessage",
    "age_ms",
    "decode_actions",
    "decode_error",
    "decode_frame",
    "decode_joints",
    "encode_actions",
    "encode_error",
    "encode_frame",
    "encode_joints",
    "message_kind",
    "now_ns",
]
