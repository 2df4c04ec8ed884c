"""The MIT-mode CAN motor codec: command frames, Damiao and CubeMars replies, special frames.

Byte layouts as the motor vendors publish them (classic CAN, standard ids, big-endian fields; docs/bridge.md):

    command  (8 bytes, on the motor's id):  p 16 | v 12 | kp 12 | kd 12 | tau_ff 12
    Damiao reply (8 bytes, on the master id): status 4 | id 4 | p 16 | v 12 | tau 12 | T_mos u8 | T_rotor u8
    CubeMars reply (6 bytes):                 id 8 | p 16 | v 12 | tau 12
    Damiao register request (8 bytes, on 0x7FF) and its reply (on the master id):
                                              id_lo | id_hi | op | rid | value u32 little-endian

A float x in [lo, hi] maps to ``floor((x - lo) * (2**bits - 1) / (hi - lo))`` and back with the inverse affine
map. Out-of-range values are clamped to [lo, hi] and the field is reported, never wrapped: wrapping p = 12.6 in
a ±12.5 range would command -12.5, a full revolution away. Non-finite values are refused outright.

The motor applies ``tau = kp (p_des - p) + kd (v_des - v) + tau_ff`` (the MIT control law).
numpy-free and dependency-free so that firmware-side code (the simulated motors) shares it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from nr3d_serve.errors import ProtocolError, SafetyError

KP_MAX = 500.0
KD_MAX = 5.0

# Special frames, sent on the motor's command id: seven 0xFF then the opcode.
ENABLE = b"\xff" * 7 + b"\xfc"
DISABLE = b"\xff" * 7 + b"\xfd"
SET_ZERO = b"\xff" * 7 + b"\xfe"
CLEAR_ERROR = b"\xff" * 7 + b"\xfb"  # Damiao: clear a latched fault (back to disabled)
SPECIAL_FRAMES = {ENABLE: "enable", DISABLE: "disable", SET_ZERO: "set_zero", CLEAR_ERROR: "clear_error"}

# Damiao register access (id 0x7FF): [id_lo, id_hi, op, rid, value...]; op 0xCC asks for a state reply.
# A read or write is answered on the motor's master id with the request's four header bytes and the value the
# register holds (after a write: the value now in effect). Writes act at once and last until power-off; only
# OP_SAVE (never sent by the bridge) copies the registers to flash.
REGISTER_ID = 0x7FF
OP_REFRESH = 0xCC
OP_READ = 0x33
OP_WRITE = 0x55
OP_SAVE = 0xAA
REGISTER_OPS = {OP_READ: "read", OP_WRITE: "write"}
UINT32_MAX = 0xFFFFFFFF
# RID 9, the CAN timeout: an enabled motor that receives no command for this long turns its torque off and
# reports STATUS_COMM_LOST. Counted in units of 50 µs (uint32); 0 disables it.
RID_CAN_TIMEOUT = 9
CAN_TIMEOUT_UNIT_S = 50e-6
# RID 10: the control mode (uint32). The bridge drives MIT mode; in another mode a Damiao motor listens on other
# ids (0x100 + id position-velocity, 0x200 + id velocity, 0x300 + id position-force) and ignores MIT frames.
RID_CTRL_MODE = 10
CTRL_MODE_MIT = 1
CTRL_MODES = {1: "MIT", 2: "position-velocity", 3: "velocity", 4: "position-force"}
# RID 21-23: the ranges the motor maps a frame's position, velocity and torque fields to (float32 bits in the
# register's uint32). A motor whose registers disagree with the bridge's MitLimits reads every command at another
# scale: a position of 1 rad encoded for +-12.5 rad means 0.25 rad to a motor mapping +-3.14.
RID_P_MAX, RID_V_MAX, RID_T_MAX = 21, 22, 23
LIMIT_REGISTERS = {"p_max": RID_P_MAX, "v_max": RID_V_MAX, "t_max": RID_T_MAX}

# Damiao status nibble (reply byte 0, high 4 bits).
STATUS_DISABLED = 0x0
STATUS_ENABLED = 0x1
STATUS_OVER_VOLTAGE = 0x8
STATUS_UNDER_VOLTAGE = 0x9
STATUS_OVER_CURRENT = 0xA
STATUS_MOS_OVER_TEMP = 0xB
STATUS_COIL_OVER_TEMP = 0xC
STATUS_COMM_LOST = 0xD
STATUS_OVERLOAD = 0xE
STATUS_NAMES = {
    STATUS_DISABLED: "disabled",
    STATUS_ENABLED: "enabled",
    STATUS_OVER_VOLTAGE: "over-voltage",
    STATUS_UNDER_VOLTAGE: "under-voltage",
    STATUS_OVER_CURRENT: "over-current",
    STATUS_MOS_OVER_TEMP: "MOS over-temperature",
    STATUS_COIL_OVER_TEMP: "coil over-temperature",
    STATUS_COMM_LOST: "communication lost (CAN timeout)",
    STATUS_OVERLOAD: "overload",
}
FAULT_CODES = frozenset(c for c in STATUS_NAMES if c >= 0x8)


def status_name(code: int | None) -> str:
    """Human name of a Damiao status nibble (``None``: the protocol reports no status)."""
    if code is None:
        return "unknown"
    return STATUS_NAMES.get(code, f"unknown status 0x{code:X}")


@dataclass(frozen=True)
class MitLimits:
    """The ranges a motor maps its fields to (its RID 21-23 registers on Damiao): +-p_max, +-v_max, +-t_max."""

    p_max: float = 12.5
    v_max: float = 30.0
    t_max: float = 10.0
    kp_max: float = KP_MAX
    kd_max: float = KD_MAX

    def __post_init__(self) -> None:
        for k in ("p_max", "v_max", "t_max", "kp_max", "kd_max"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SafetyError(f"MIT limit {k}={v!r} is invalid: expected a finite number > 0")


@dataclass(frozen=True)
class MitCommand:
    """One MIT command: desired position (rad), velocity (rad/s), gains, feed-forward torque (N·m)."""

    p: float = 0.0
    v: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    tau: float = 0.0


ZERO_GAINS = MitCommand()  # kp = kd = tau = 0: the motor applies no torque whatever p and v say


@dataclass(frozen=True)
class MotorReply:
    """A decoded reply. ``status`` is the Damiao status nibble (``None`` for protocols without one)."""

    motor_id: int
    status: int | None
    p: float
    v: float
    tau: float
    temp_mos: float | None = None
    temp_rotor: float | None = None


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> tuple[int, bool]:
    """Map x in [lo, hi] to an unsigned ``bits``-bit int; returns (value, clamped). Non-finite x is refused."""
    if not math.isfinite(x):
        raise SafetyError(f"refusing to encode {x!r}: motor command values must be finite")
    clamped = x < lo or x > hi
    x = min(max(x, lo), hi)
    top = (1 << bits) - 1
    return min(int((x - lo) * top / (hi - lo)), top), clamped


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Inverse of :func:`float_to_uint` (to within one quantisation step)."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(cmd: MitCommand, limits: MitLimits) -> tuple[bytes, tuple[str, ...]]:
    """Pack a command into 8 bytes; returns the bytes and the names of the fields that had to be clamped."""
    p, cp = float_to_uint(cmd.p, -limits.p_max, limits.p_max, 16)
    v, cv = float_to_uint(cmd.v, -limits.v_max, limits.v_max, 12)
    kp, ckp = float_to_uint(cmd.kp, 0.0, limits.kp_max, 12)
    kd, ckd = float_to_uint(cmd.kd, 0.0, limits.kd_max, 12)
    t, ct = float_to_uint(cmd.tau, -limits.t_max, limits.t_max, 12)
    data = bytes(
        [
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (kp >> 8),
            kp & 0xFF,
            kd >> 4,
            ((kd & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        ]
    )
    clamped = tuple(
        n for n, c in zip(("p", "v", "kp", "kd", "tau"), (cp, cv, ckp, ckd, ct), strict=True) if c
    )
    return data, clamped


def unpack_command(data: bytes | bytearray, limits: MitLimits) -> MitCommand:
    """Decode an 8-byte command frame (the motor's side); special frames are not commands."""
    d = _check_len(data, 8, "MIT command")
    if bytes(d) in SPECIAL_FRAMES:
        raise ProtocolError(
            f"frame {bytes(d).hex()} is the special frame {SPECIAL_FRAMES[bytes(d)]!r}, not a command"
        )
    p = (d[0] << 8) | d[1]
    v = (d[2] << 4) | (d[3] >> 4)
    kp = ((d[3] & 0xF) << 8) | d[4]
    kd = (d[5] << 4) | (d[6] >> 4)
    t = ((d[6] & 0xF) << 8) | d[7]
    return MitCommand(
        p=uint_to_float(p, -limits.p_max, limits.p_max, 16),
        v=uint_to_float(v, -limits.v_max, limits.v_max, 12),
        kp=uint_to_float(kp, 0.0, limits.kp_max, 12),
        kd=uint_to_float(kd, 0.0, limits.kd_max, 12),
        tau=uint_to_float(t, -limits.t_max, limits.t_max, 12),
    )


def _state_fields(p: float, v: float, tau: float, limits: MitLimits) -> tuple[int, int, int]:
    # A reply reports the truth as far as its range allows: a position outside +-P_MAX saturates.
    pu, _ = float_to_uint(p, -limits.p_max, limits.p_max, 16)
    vu, _ = float_to_uint(v, -limits.v_max, limits.v_max, 12)
    tu, _ = float_to_uint(tau, -limits.t_max, limits.t_max, 12)
    return pu, vu, tu


def pack_damiao_reply(reply: MotorReply, limits: MitLimits) -> bytes:
    """The motor's side of a Damiao reply (used by the simulated firmware)."""
    status = STATUS_DISABLED if reply.status is None else reply.status
    if not 0 <= status <= 0xF:
        raise ProtocolError(f"Damiao status {status!r} does not fit in 4 bits")
    pu, vu, tu = _state_fields(reply.p, reply.v, reply.tau, limits)
    t_mos, t_rot = (int(min(max(round(t or 0.0), 0), 255)) for t in (reply.temp_mos, reply.temp_rotor))
    head = (status << 4) | (reply.motor_id & 0xF)
    return bytes([head, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF, t_mos, t_rot])


def unpack_damiao_reply(data: bytes | bytearray, limits: MitLimits) -> MotorReply:
    """Decode a Damiao reply: status | id nibble, position 16, velocity 12, torque 12, MOS and rotor °C."""
    d = _check_len(data, 8, "Damiao reply")
    p = (d[1] << 8) | d[2]
    v = (d[3] << 4) | (d[4] >> 4)
    t = ((d[4] & 0xF) << 8) | d[5]
    return MotorReply(
        motor_id=d[0] & 0xF,
        status=d[0] >> 4,
        p=uint_to_float(p, -limits.p_max, limits.p_max, 16),
        v=uint_to_float(v, -limits.v_max, limits.v_max, 12),
        tau=uint_to_float(t, -limits.t_max, limits.t_max, 12),
        temp_mos=float(d[6]),
        temp_rotor=float(d[7]),
    )


def pack_cubemars_reply(reply: MotorReply, limits: MitLimits) -> bytes:
    """The motor's side of a 6-byte CubeMars AK reply: id, position 16, velocity 12, torque 12."""
    pu, vu, tu = _state_fields(reply.p, reply.v, reply.tau, limits)
    return bytes(
        [reply.motor_id & 0xFF, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF]
    )


def unpack_cubemars_reply(data: bytes | bytearray, limits: MitLimits) -> MotorReply:
    """Decode a CubeMars AK reply (6 bytes or more; trailing temperature/error bytes are ignored)."""
    d = _check_len(data, 6, "CubeMars reply", at_least=True)
    p = (d[1] << 8) | d[2]
    v = (d[3] << 4) | (d[4] >> 4)
    t = ((d[4] & 0xF) << 8) | d[5]
    return MotorReply(
        motor_id=d[0],
        status=None,
        p=uint_to_float(p, -limits.p_max, limits.p_max, 16),
        v=uint_to_float(v, -limits.v_max, limits.v_max, 12),
        tau=uint_to_float(t, -limits.t_max, limits.t_max, 12),
    )


def refresh_request(can_id: int) -> bytes:
    """Damiao register frame (sent on 0x7FF) asking motor ``can_id`` for a state reply."""
    return bytes([can_id & 0xFF, (can_id >> 8) & 0xFF, OP_REFRESH, 0x00])


def _check_register_address(can_id: int, rid: int) -> None:
    for name, v, hi in (("can_id", can_id, 0x7FF), ("rid", rid, 0xFF)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
            raise ProtocolError(f"register access: {name}={v!r} is out of range (0..{hi:#x})")


def register_read_request(can_id: int, rid: int) -> bytes:
    """Damiao register frame (sent on 0x7FF) asking motor ``can_id`` for register ``rid``; the value is 0."""
    _check_register_address(can_id, rid)
    return bytes([can_id & 0xFF, can_id >> 8, OP_READ, rid, 0, 0, 0, 0])


def register_write_request(can_id: int, rid: int, value: int) -> bytes:
    """Damiao register frame (sent on 0x7FF) writing the uint32 ``value`` into motor ``can_id``'s ``rid``.

    The write takes effect at once and is lost at power-off (nothing is saved to flash)."""
    _check_register_address(can_id, rid)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= UINT32_MAX:
        raise ProtocolError(f"register {rid} write: value={value!r} is not a uint32 (0..{UINT32_MAX})")
    return bytes([can_id & 0xFF, can_id >> 8, OP_WRITE, rid]) + value.to_bytes(4, "little")


def is_register_reply(data: bytes | bytearray, can_id: int, op: int, rid: int) -> bool:
    """Whether a frame on the master id answers the register request (can_id, op, rid): all four header
    bytes match. A state reply on the same id is told apart this way, not by its length (both are 8 bytes)."""
    d = bytes(data)
    return len(d) >= 4 and d[:4] == bytes([can_id & 0xFF, (can_id >> 8) & 0xFF, op, rid])


def parse_register_reply(data: bytes | bytearray, can_id: int, op: int, rid: int) -> int:
    """The uint32 value in motor ``can_id``'s reply to register request (op, rid).

    ProtocolError when the frame is not that reply: not 8 bytes, or another motor's id, op or register."""
    d = _check_len(data, 8, f"register {rid} {REGISTER_OPS.get(op, hex(op))} reply")
    got_id = d[0] | (d[1] << 8)
    for what, got, want in (("motor id", got_id, can_id), ("op", d[2], op), ("register", d[3], rid)):
        if got != want:
            raise ProtocolError(
                f"register reply {d.hex()}: {what} {got:#x}, expected {want:#x} (not the reply to this request)"
            )
    return int.from_bytes(d[4:8], "little")


def pack_register_reply(can_id: int, op: int, rid: int, value: int) -> bytes:
    """The motor's side of a register reply (used by the simulated firmware)."""
    _check_register_address(can_id, rid)
    if not 0 <= op <= 0xFF or not 0 <= value <= UINT32_MAX:
        raise ProtocolError(f"register reply: op={op!r} or value={value!r} out of range")
    return bytes([can_id & 0xFF, can_id >> 8, op, rid]) + value.to_bytes(4, "little")


def float_to_register(x: float) -> int:
    """A float as the uint32 holding its float32 bits (RID 21-23 and Damiao's other float registers)."""
    return struct.unpack("<I", struct.pack("<f", x))[0]


def register_to_float(value: int) -> float:
    """The float32 whose bits a register's uint32 holds."""
    return struct.unpack("<f", struct.pack("<I", value & UINT32_MAX))[0]


def can_timeout_units(seconds: float, allow_off: bool = False) -> int:
    """A CAN timeout in seconds as RID 9's count of 50 µs units, rounded to the nearest unit.

    ProtocolError when it is not finite, or outside 1..UINT32_MAX units (0, off, only with ``allow_off``)."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        raise ProtocolError(f"CAN timeout {seconds!r} s is not a finite number of seconds")
    huge = abs(seconds) > 2 * UINT32_MAX * CAN_TIMEOUT_UNIT_S  # checked first: rounding it could overflow
    units = 0 if huge else round(seconds / CAN_TIMEOUT_UNIT_S)
    if huge or not (0 if allow_off else 1) <= units <= UINT32_MAX:
        count = "more than a uint32 of" if huge else f"{units}"
        raise ProtocolError(
            f"CAN timeout {seconds!r} s is {count} units of 50 µs: expected {0 if allow_off else 1}..{UINT32_MAX}"
            f" ({CAN_TIMEOUT_UNIT_S:g} s .. {UINT32_MAX * CAN_TIMEOUT_UNIT_S:g} s)"
        )
    return units


def can_timeout_seconds(units: int) -> float:
    """RID 9's count of 50 µs units in seconds (0: the motor's timeout is off)."""
    return units * CAN_TIMEOUT_UNIT_S


def special_kind(data: bytes | bytearray) -> str | None:
    """'enable', 'disable', 'set_zero', 'clear_error' for a special frame, else None."""
    return SPECIAL_FRAMES.get(bytes(data))


def _check_len(data: bytes | bytearray, n: int, what: str, at_least: bool = False) -> bytes:
    d = bytes(data)
    if (len(d) < n) if at_least else (len(d) != n):
        raise ProtocolError(
            f"{what}: expected {'at least ' if at_least else ''}{n} bytes, got {len(d)} ({d.hex()})"
        )
    return d
