"""Wire protocol v1: every message kind round-trips; malformed bytes are refused with the reason."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from nr3d_serve.errors import ProtocolError
from nr3d_serve.protocol import (
    EncodedImage,
    ErrorMessage,
    FrameMessage,
    JointsMessage,
    decode_actions,
    decode_error,
    decode_frame,
    decode_joints,
    encode_actions,
    encode_error,
    encode_frame,
    encode_joints,
    message_kind,
)
from nr3d_serve.spec import ActionChunk


def _frame() -> FrameMessage:
    k = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]], np.float32)
    return FrameMessage(
        robot_id="arm1",
        seq=42,
        stamp_ns=1_700_000_000_000_000_000,
        images=[
            EncodedImage("front", "jpeg", b"\xff\xd8\xffjpegdata"),
            EncodedImage("wrist", "rgb8", bytes(2 * 3 * 3), 2, 3),
        ],
        state=np.array([0.1, -0.2, 0.3], np.float32),
        intrinsics={"front": k},
        meta={"task": "pick"},
    )


def test_frame_round_trip() -> None:
    f = _frame()
    g = decode_frame(encode_frame(f))
    assert (g.robot_id, g.seq, g.stamp_ns, g.meta) == (f.robot_id, f.seq, f.stamp_ns, f.meta)
    assert [(i.camera, i.encoding, i.data, i.height, i.width) for i in g.images] == [
        (i.camera, i.encoding, i.data, i.height, i.width) for i in f.images
    ]
    np.testing.assert_array_equal(g.state, f.state)
    np.testing.assert_array_equal(g.intrinsics["front"], f.intrinsics["front"])
    assert message_kind(encode_frame(f)) == "frame"


def test_actions_error_joints_round_trip() -> None:
    a = np.arange(12, dtype=np.float32).reshape(4, 3) / 7
    chunk = ActionChunk(a, ("x", "y", "z"), seq=5, frame_stamp_ns=9, model_id="m", timing_ms={"total": 1.5})
    got, header = decode_actions(encode_actions(chunk, robot_id="arm1"))
    np.testing.assert_array_equal(got.actions, a)
    assert (got.names, got.seq, got.frame_stamp_ns, got.model_id, got.timing_ms) == (
        ("x", "y", "z"),
        5,
        9,
        "m",
        {"total": 1.5},
    )
    assert header["robot_id"] == "arm1" and header["sent_stamp_ns"] > 0
    e = decode_error(encode_error(ErrorMessage("stale", "too old", seq=3, robot_id="arm1")))
    assert (e.code, e.message, e.seq, e.robot_id) == ("stale", "too old", 3, "arm1")
    j = JointsMessage(
        "arm1", 7, ("a", "b"), np.array([0.5, 1.0]), velocities=np.array([0.0, -1.0]), status="estop", seq=2
    )
    k = decode_joints(encode_joints(j))
    assert (k.robot_id, k.stamp_ns, k.names, k.seq, k.status) == ("arm1", 7, ("a", "b"), 2, "estop")
    assert k.efforts is None
    np.testing.assert_array_equal(k.positions, [0.5, 1.0])
    np.testing.assert_array_equal(k.velocities, [0.0, -1.0])


@pytest.mark.parametrize("seq", [2**63, -(2**63) - 1, True, 1.5, "7"])
def test_an_error_with_an_unusable_seq_is_still_sent_without_it(seq: object) -> None:
    """A C++ peer reads every seq as int64: an error message leaves out a seq that is not one, rather than
    writing an integer it cannot read (or refusing to report the error at all)."""
    raw = encode_error(ErrorMessage("internal", "boom", seq=seq, robot_id="arm1"))  # type: ignore[arg-type]
    header = json.loads(raw[12 : 12 + struct.unpack_from("<I", raw, 8)[0]])
    assert "seq" not in header and header["code"] == "internal"
    e = decode_error(raw)
    assert (e.code, e.message, e.seq) == ("internal", "boom", None)
    assert decode_error(encode_error(ErrorMessage("stale", "old", seq=np.int64(2**62)))).seq == 2**62


def test_decode_actions_of_an_error_message_raises_with_its_text() -> None:
    with pytest.raises(ProtocolError, match=r"bad_request.*no camera"):
        decode_actions(encode_error(ErrorMessage("bad_request", "no camera")))


def _raw(
    header: dict, payload: bytes = b"", kind: int = 1, version: int = 1, magic: bytes = b"NR3D"
) -> bytes:
    h = json.dumps(header).encode()
    return struct.pack("<4sBBHI", magic, version, kind, 0, len(h)) + h + payload


def _raw_text(header: str) -> bytes:
    h = header.encode()
    return struct.pack("<4sBBHI", b"NR3D", 1, 1, 0, len(h)) + h


GOOD_HEADER = {
    "robot_id": "r",
    "seq": 1,
    "stamp_ns": 1,
    "state": [0.0],
    "images": [{"camera": "front", "encoding": "jpeg", "blob": 0}],
    "blobs": [{"offset": 0, "length": 3}],
}


@pytest.mark.parametrize(
    ("buf", "match"),
    [
        (b"", "too short"),
        (b"XXXX" + bytes(8), "bad magic"),
        (_raw(GOOD_HEADER, b"abc", version=9), "version 9"),
        (_raw(GOOD_HEADER, b"abc", kind=77), "unknown message kind 77"),
        (struct.pack("<4sBBHI", b"NR3D", 1, 1, 0, 1000) + b"{}", "header length 1000"),
        (struct.pack("<4sBBHI", b"NR3D", 1, 1, 0, 4) + b"{{{{", "header is not valid JSON"),
        (_raw_text('{"seq": ' + "1" * 5000 + "}"), "header is not valid JSON"),  # over Python's digit limit
        (_raw_text("[" * 100_000 + "]" * 100_000), "nested too deeply"),
        (_raw(dict(GOOD_HEADER, state=[10**400]), b"abc"), "beyond float32's range"),
        (_raw(dict(GOOD_HEADER, state=[1e300]), b"abc"), "beyond float32's range"),
        (
            _raw(
                dict(GOOD_HEADER, images=[{"camera": "f", "encoding": "jpeg", "blob": 0, "height": "48px"}]),
                b"abc",
            ),
            "height must be a non-negative integer",
        ),
        (
            _raw(
                dict(
                    GOOD_HEADER,
                    images=[{"camera": "f", "encoding": "rgb8", "blob": 0, "height": 1.9, "width": 1}],
                ),
                b"abc",
            ),
            "height must be a non-negative integer",
        ),
        (_raw(dict(GOOD_HEADER, blobs=[{"offset": 0, "length": 99}]), b"abc"), "outside"),
        (_raw(dict(GOOD_HEADER, blobs=[{"offset": -2, "length": 1}]), b"abc"), "outside"),  # not from the end
        (_raw(dict(GOOD_HEADER, blobs=[{"offset": 2, "length": -1}]), b"abc"), "outside"),
        (_raw_text('{"pad": "' + "x" * (1 << 20) + '"}'), "header length"),  # over MAX_HEADER_BYTES
        (_raw(dict(GOOD_HEADER, state=[float("nan")]), b"abc"), "NaN"),
        (_raw(dict(GOOD_HEADER, state="zero"), b"abc"), "list of numbers"),
        (_raw(dict(GOOD_HEADER, images=[]), b"abc"), "non-empty 'images'"),
        (
            _raw(dict(GOOD_HEADER, images=[{"camera": "f", "encoding": "gif", "blob": 0}]), b"abc"),
            "unknown encoding",
        ),
        (_raw(dict(GOOD_HEADER, images=[{"camera": "f", "encoding": "jpeg", "blob": 5}]), b"abc"), "blob 5"),
        (
            _raw(
                dict(
                    GOOD_HEADER,
                    images=[{"camera": "f", "encoding": "rgb8", "blob": 0, "height": 2, "width": 2}],
                ),
                b"abc",
            ),
            "rgb8 needs",
        ),
        (_raw(dict(GOOD_HEADER, seq="1"), b"abc"), "seq must be an integer"),
        (_raw(dict(GOOD_HEADER, seq=2**63), b"abc"), "seq must fit a signed 64-bit"),  # what a C++ peer reads
        (_raw(dict(GOOD_HEADER, stamp_ns=-(2**63) - 1), b"abc"), "stamp_ns must fit a signed 64-bit"),
        # only 0 means unstamped: a negative stamp would skip the service's staleness check
        (_raw(dict(GOOD_HEADER, stamp_ns=-5), b"abc"), "'stamp_ns' must be >= 0"),
        (_raw(dict(GOOD_HEADER, intrinsics={"f": [1, 2, 3]}), b"abc"), "9 numbers"),
        (_raw(GOOD_HEADER, b"abc", kind=2), "expected a frame message"),
        # many images on one blob would each copy it: a 1 MB body could cost gigabytes before any check
        (
            _raw(
                dict(
                    GOOD_HEADER, images=[{"camera": f"c{i}", "encoding": "png", "blob": 0} for i in range(3)]
                ),
                b"abc",
            ),
            "3 images but carries 1 blobs",
        ),
        (
            _raw(
                dict(
                    GOOD_HEADER,
                    images=[{"camera": c, "encoding": "png", "blob": 0} for c in ("a", "b")],
                    blobs=[{"offset": 0, "length": 3}, {"offset": 0, "length": 3}],
                ),
                b"abc",
            ),
            "blob 0, which an earlier image uses",
        ),
    ],
)
def test_malformed_frames_are_refused_with_the_reason(buf: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode_frame(buf)


def test_encoder_refuses_non_finite_state_and_negative_stamps() -> None:
    f = _frame()
    f.stamp_ns = -1
    with pytest.raises(ProtocolError, match="'stamp_ns' must be >= 0"):
        encode_frame(f)
    f = _frame()
    f.state = np.array([np.inf], np.float32)
    with pytest.raises(ProtocolError, match="NaN or infinite"):
        encode_frame(f)
    f = _frame()
    f.intrinsics["front"][0, 2] = np.nan
    with pytest.raises(ProtocolError, match=r"intrinsics\['front'\] contains NaN or infinite"):
        encode_frame(f)


def _actions_with(header: dict, payload: bytes) -> bytes:
    good = {"seq": 1, "frame_stamp_ns": 2, "names": ["a", "b"], "shape": [1, 2], "dtype": "float32-le"}
    return _raw({**good, **header, "blobs": [{"offset": 0, "length": len(payload)}]}, payload, kind=2)


def _joints_with(**fields: object) -> bytes:
    good = {"stamp_ns": 1, "names": ["a", "b"], "positions": [0.0, 1.0]}
    return _raw({**good, **fields}, kind=4)


@pytest.mark.parametrize(
    ("decode", "buf", "match"),
    [
        # the robot executes what decode_actions returns: never a NaN or an infinity
        (decode_actions, _actions_with({}, np.array([0.0, np.nan], "<f4").tobytes()), "NaN or infinite"),
        (decode_actions, _actions_with({}, np.array([np.inf, 0.0], "<f4").tobytes()), "NaN or infinite"),
        (decode_actions, _actions_with({"names": ["a"]}, bytes(8)), "must list 2 names"),
        (decode_actions, _actions_with({"dtype": "float64"}, bytes(8)), "dtype 'float64' not supported"),
        (decode_actions, _actions_with({"shape": [2, 0]}, bytes(0)), "positive integers"),
        # timing_ms reaches the client's logs and metrics: a ProtocolError, never a TypeError in a callback
        (decode_actions, _actions_with({"timing_ms": "fast"}, bytes(8)), "'timing_ms' must be an object"),
        (decode_actions, _actions_with({"timing_ms": [1]}, bytes(8)), "'timing_ms' must be an object"),
        (decode_actions, _actions_with({"timing_ms": {"total": "fast"}}, bytes(8)), "finite numbers"),
        (decode_actions, _actions_with({"timing_ms": {"total": float("nan")}}, bytes(8)), "finite numbers"),
        (decode_actions, _actions_with({"timing_ms": {"total": True}}, bytes(8)), "finite numbers"),
        # each joint one position: a short list would shift every joint after the gap
        (decode_joints, _joints_with(positions=[0.0]), "positions must have 2 numbers, got 1"),
        (decode_joints, _joints_with(velocities=[0.0, 1.0, 2.0]), "velocities must have 2 numbers"),
        (decode_joints, _joints_with(efforts=[np.nan, 0.0]), "NaN"),
        (decode_joints, _joints_with(names=[]), "non-empty list"),
    ],
)
def test_malformed_actions_and_joints_are_refused_with_the_reason(decode, buf: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode(buf)


def test_encoders_refuse_sequence_numbers_beyond_int64() -> None:
    f = _frame()
    f.seq = 2**64
    with pytest.raises(ProtocolError, match=r"frame\.seq must fit a signed 64-bit"):
        encode_frame(f)
    chunk = ActionChunk(np.zeros((2, 2), np.float32), ("a", "b"), seq=2**63 - 1)
    assert decode_actions(encode_actions(chunk))[0].seq == 2**63 - 1  # the largest one goes through
    with pytest.raises(ProtocolError, match=r"actions\.frame_stamp_ns must fit"):
        encode_actions(ActionChunk(np.zeros((2, 2), np.float32), ("a", "b"), frame_stamp_ns=-(2**64)))


def test_actions_with_wrong_payload_length_are_refused() -> None:
    chunk = ActionChunk(np.zeros((2, 2), np.float32), ("a", "b"))
    buf = bytearray(encode_actions(chunk))
    with pytest.raises(ProtocolError, match="outside the 12-byte payload"):
        decode_actions(bytes(buf[:-4]))


def _by_the_documented_layout(buf: bytes) -> tuple[int, dict, bytes]:
    """A peer's decoder written from docs/protocol.md alone: u32 LE header length at offset 8, JSON, payload."""
    magic, version, kind, reserved, hlen = struct.unpack_from("<4sBBHI", buf, 0)
    assert (magic, version, reserved) == (b"NR3D", 1, 0)
    return kind, json.loads(buf[12 : 12 + hlen].decode("utf-8")), buf[12 + hlen :]


def test_messages_follow_the_documented_byte_layout() -> None:
    """What a C++ peer reads: kind byte, JSON header, blobs by offset, actions as little-endian float32 rows."""
    a = np.array([[1.5, -2.0, 0.25], [3.0, 4.5, -0.125]], np.float32)
    chunk = ActionChunk(a, ("x", "y", "z"), seq=5, frame_stamp_ns=9, model_id="m")
    kind, h, payload = _by_the_documented_layout(encode_actions(chunk, robot_id="arm1"))
    assert kind == 2 and h["shape"] == [2, 3] and h["dtype"] == "float32-le" and h["names"] == ["x", "y", "z"]
    assert (h["robot_id"], h["seq"], h["frame_stamp_ns"]) == ("arm1", 5, 9)
    (blob,) = h["blobs"]
    raw = payload[blob["offset"] : blob["offset"] + blob["length"]]
    assert raw == struct.pack("<6f", 1.5, -2.0, 0.25, 3.0, 4.5, -0.125)  # row-major: time, then dimension
    f = _frame()
    kind, h, payload = _by_the_documented_layout(encode_frame(f))
    assert kind == 1 and (h["robot_id"], h["seq"], h["stamp_ns"]) == ("arm1", 42, f.stamp_ns)
    for im, e in zip(f.images, h["images"], strict=True):
        b = h["blobs"][e["blob"]]
        assert payload[b["offset"] : b["offset"] + b["length"]] == im.data
        assert (e["camera"], e["encoding"], e["height"], e["width"]) == (
            im.camera,
            im.encoding,
            im.height,
            im.width,
        )
    assert h["intrinsics"]["front"] == f.intrinsics["front"].ravel().tolist()  # 9 numbers, row-major
    kind, h, payload = _by_the_documented_layout(encode_error(ErrorMessage("stale", "too old", seq=3)))
    assert kind == 3 and (h["code"], h["message"], h["seq"]) == ("stale", "too old", 3) and payload == b""
    j = JointsMessage("arm1", 7, ("a", "b"), np.array([0.5, 1.0]), status="estop", seq=2)
    kind, h, _ = _by_the_documented_layout(encode_joints(j))
    assert kind == 4 and h["positions"] == [0.5, 1.0] and h["status"] == "estop" and h["names"] == ["a", "b"]
