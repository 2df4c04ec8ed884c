"""Simulated MIT-mode Damiao motors on a python-can bus: the firmware half of the simulated arm.

A :class:`SimMotorBank` listens on its own ``can.BusABC`` (a ``virtual`` bus in one process, or any real
adapter) and answers every frame addressed to one of its motors at once, from a ``can.Notifier`` thread, like
hardware does. The physics (MuJoCo, or a trivial integrator in tests) calls :meth:`SimMotorBank.torques` every
substep to get the MIT-law torque and reports the resulting state with :meth:`update_measurement`.

Modelled firmware behaviour (the Damiao MIT-mode protocol, docs/bridge.md):
- enable (FF..FC), disable (FD), set-zero (FE: the present position becomes 0), clear-error (FB);
- the last command is kept while disabled and applied on enable (the "kick" hazard is real here too);
- CAN timeout: enabled and no frame within the timeout of *sim* time -> status D, torque off, latched. The
  timeout is register RID 9 (50 µs units): ``SimMotorConfig.can_timeout_s`` is its power-on value, and a
  register write (0x55, RID 9) on 0x7FF changes it at once, enabled or not; a read (0x33) reports it. Both
  are answered on the master id with [id_lo, id_hi, op, 9, value u32 LE]. A read of RID 21-23 reports the
  motor's p_max / v_max / t_max (float32 bits), the ranges its frames use, and of RID 10 its control mode
  (MIT; set_control_mode puts it in another, where it ignores MIT frames). Other registers, writes to RID 21-23
  and save-to-flash (0xAA) are not modelled: ignored without a reply. Register frames do not count as commands
  for the timeout;
- torque clamped to min(T_MAX, torque_limit); faults (inject_fault), silence (set_silent) and register
  firmware that ignores or refuses writes (set_registers_silent, set_registers_read_only) as test hooks.
Only python-can and numpy: no MuJoCo import, so the bank also runs against a real CAN adapter.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from nr3d_clients.motors import mit
from nr3d_serve.errors import ConfigError, ProtocolError


@dataclass(frozen=True)
class SimMotorConfig:
    """One simulated motor: ids, MIT ranges, the physical torque limit (N·m) and the power-on CAN timeout
    (s, RID 9 in flash; 0 = off) until a register write changes it."""

    name: str
    can_id: int
    master_id: int
    p_max: float = 12.5
    v_max: float = 30.0
    t_max: float = 10.0
    torque_limit: float = 1.0
    can_timeout_s: float = 0.2
    temp_mos: float = 35.0
    temp_rotor: float = 32.0

    def __post_init__(self) -> None:
        for k in ("p_max", "v_max", "t_max", "torque_limit"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(
                    f"sim motor {self.name!r}: {k}={v!r} is invalid: expected a finite number > 0"
                )
        if not (math.isfinite(self.can_timeout_s) and self.can_timeout_s >= 0):
            raise ConfigError(
                f"sim motor {self.name!r}: can_timeout_s={self.can_timeout_s!r} must be >= 0 (0 = off)"
            )
        try:
            mit.can_timeout_units(self.can_timeout_s, allow_off=True)
        except ProtocolError:
            raise ConfigError(
                f"sim motor {self.name!r}: can_timeout_s={self.can_timeout_s!r} does not fit RID 9's uint32 of"
                " 50 µs units"
            ) from None
        if not (0 < self.can_id < 0x7FF and 0 <= self.master_id <= 0x7FF and self.master_id != self.can_id):
            raise ConfigError(
                f"sim motor {self.name!r}: bad ids can_id={self.can_id!r} master_id={self.master_id!r}"
            )

    @property
    def limits(self) -> mit.MitLimits:
        return mit.MitLimits(self.p_max, self.v_max, self.t_max)


@dataclass
class _Motor:
    cfg: SimMotorConfig
    status: int = mit.STATUS_DISABLED
    cmd: mit.MitCommand = mit.ZERO_GAINS
    last_rx_s: float = 0.0
    offset: float = 0.0  # physics angle of the motor's zero
    q: float = 0.0
    qd: float = 0.0
    tau: float = 0.0
    silent: bool = False
    registers_silent: bool = False  # firmware that ignores register access on 0x7FF (test hook)
    registers_read_only: bool = False  # firmware that answers writes but keeps its value (test hook)
    control_mode: int = mit.CTRL_MODE_MIT  # RID 10; in another mode MIT frames are ignored (test hook)
    timeout_units: int = 0  # RID 9, the CAN timeout in 50 µs units (0 = off); set from the config at power-on
    frames: dict[str, int] = field(
        default_factory=lambda: {
            "command": 0,
            "enable": 0,
            "disable": 0,
            "register_write": 0,
            "register_read": 0,
        }
    )

    def __post_init__(self) -> None:
        self.timeout_units = mit.can_timeout_units(self.cfg.can_timeout_s, allow_off=True)


_LIMIT_FIELDS = {rid: field for field, rid in mit.LIMIT_REGISTERS.items()}  # RID 21-23 -> config field


class SimMotorBank:
    """A bank of simulated Damiao motors answering on ``bus``; ``clock`` returns sim time in seconds."""

    def __init__(self, bus: can.BusABC, motors: Sequence[SimMotorConfig], clock: Callable[[], float]) -> None:
        names = [m.name for m in motors]
        if not motors or len(set(names)) != len(names) or len({m.can_id for m in motors}) != len(motors):
            raise ConfigError(
                f"sim motors need unique names and can_ids, got {[(m.name, m.can_id) for m in motors]}"
            )
        self.bus = bus
        self.clock = clock
        self.names = tuple(names)
        self._motors = [_Motor(m) for m in motors]
        self._by_id = {m.cfg.can_id: m for m in self._motors}
        self._by_name = {m.cfg.name: m for m in self._motors}
        self._lock = threading.Lock()
        self._notifier: can.Notifier | None = None
        self.errors: list[
            str
        ] = []  # what the firmware could not parse or send (visible to tests and sim logs)

    # --- lifecycle ---------------------------------------------------------------------------------------

    def start(self) -> None:
        if self._notifier is None:
            # A plain callable listener: the Notifier calls it from its thread for every frame.
            self._notifier = can.Notifier(self.bus, [self.on_message_received], timeout=0.05)

    def stop(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None

    def __enter__(self) -> SimMotorBank:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- firmware: frames in, replies out ------------------------------------------------------------------

    def on_message_received(self, msg: can.Message) -> None:
        """The firmware: act on one received frame and answer it at once."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        data = bytes(msg.data)
        with self._lock:
            if msg.arbitration_id == mit.REGISTER_ID:
                reply = self._on_register(data)
            else:
                m = self._by_id.get(msg.arbitration_id)
                ignored = m is None or m.silent or m.control_mode != mit.CTRL_MODE_MIT
                reply = None if ignored else self._on_frame(m, data)
        if reply is not None:
            try:
                self.bus.send(reply)
            except can.CanError as e:  # a real motor cannot report this either; keep it for the tests
                self.errors.append(f"reply send failed: {e}")

    def _on_frame(self, m: _Motor, data: bytes) -> can.Message | None:
        now = self.clock()
        kind = mit.special_kind(data)
        faulted = m.status in mit.FAULT_CODES
        if kind == "enable":
            m.frames["enable"] += 1
            if not faulted:  # a latched fault must be cleared first
                m.status = mit.STATUS_ENABLED
        elif kind == "disable":
            m.frames["disable"] += 1
            if not faulted:
                m.status = mit.STATUS_DISABLED
        elif kind == "set_zero":
            m.offset = m.q
        elif kind == "clear_error":
            m.status = mit.STATUS_DISABLED
        elif len(data) == 8:
            m.frames["command"] += 1
            m.cmd = mit.unpack_command(data, m.cfg.limits)
        else:
            self.errors.append(f"motor {m.cfg.name!r}: ignored {len(data)}-byte frame {data.hex()}")
            return None
        m.last_rx_s = now
        return self._reply(m)

    def _on_register(self, data: bytes) -> can.Message | None:
        if len(data) < 3:
            return None
        m = self._by_id.get(data[0] | (data[1] << 8))
        if m is None or m.silent:
            return None
        op = data[2]
        if op == mit.OP_REFRESH:
            return self._reply(m)
        if op == mit.OP_READ and len(data) >= 4 and data[3] in (*_LIMIT_FIELDS, mit.RID_CTRL_MODE):
            m.frames["register_read"] += 1
            if m.registers_silent:
                return None
            rid = data[3]
            held = (
                m.control_mode
                if rid == mit.RID_CTRL_MODE
                else mit.float_to_register(getattr(m.cfg, _LIMIT_FIELDS[rid]))
            )
            value = mit.pack_register_reply(m.cfg.can_id, op, rid, held)
            return can.Message(arbitration_id=m.cfg.master_id, data=value, is_extended_id=False)
        if op not in (mit.OP_READ, mit.OP_WRITE) or len(data) < 4 or data[3] != mit.RID_CAN_TIMEOUT:
            return None  # other registers, writes to RID 21-23 and save-to-flash are not modelled
        if op == mit.OP_WRITE:
            if len(data) != 8:
                self.errors.append(
                    f"motor {m.cfg.name!r}: ignored {len(data)}-byte register write {data.hex()}"
                )
                return None
            m.frames["register_write"] += 1
            if m.registers_silent:
                return None
            if not m.registers_read_only:
                m.timeout_units = int.from_bytes(data[4:8], "little")  # at once, enabled or not
        else:
            m.frames["register_read"] += 1
            if m.registers_silent:
                return None
        value = mit.pack_register_reply(m.cfg.can_id, op, mit.RID_CAN_TIMEOUT, m.timeout_units)
        return can.Message(arbitration_id=m.cfg.master_id, data=value, is_extended_id=False)

    def _reply(self, m: _Motor) -> can.Message:
        r = mit.MotorReply(
            m.cfg.can_id, m.status, m.q - m.offset, m.qd, m.tau, m.cfg.temp_mos, m.cfg.temp_rotor
        )
        return can.Message(
            arbitration_id=m.cfg.master_id, data=mit.pack_damiao_reply(r, m.cfg.limits), is_extended_id=False
        )

    # --- physics side ----------------------------------------------------------------------------------

    def torques(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """MIT-law torques (N·m) for physics angles ``q`` (rad) and rates ``qd`` (rad/s), in motor order.

        tau = kp (p_des - p) + kd (v_des - v) + tau_ff with p = q - zero offset, when enabled; 0 when disabled,
        faulted or CAN-timed-out; clamped to +-min(T_MAX, torque_limit).
        """
        q = np.asarray(q, dtype=np.float64).reshape(-1)  # (n_motors,)
        qd = np.asarray(qd, dtype=np.float64).reshape(-1)  # (n_motors,)
        if q.shape != (len(self._motors),) or qd.shape != q.shape:
            raise ValueError(
                f"expected {len(self._motors)} joint angles and rates, got {q.shape} and {qd.shape}"
            )
        out = np.zeros(len(self._motors))
        now = self.clock()
        with self._lock:
            for i, m in enumerate(self._motors):
                to = mit.can_timeout_seconds(m.timeout_units)
                if m.status == mit.STATUS_ENABLED and to > 0 and now - m.last_rx_s > to:
                    m.status = mit.STATUS_COMM_LOST
                if m.status != mit.STATUS_ENABLED:
                    continue
                c = m.cmd
                tau = c.kp * (c.p - (q[i] - m.offset)) + c.kd * (c.v - qd[i]) + c.tau
                lim = min(m.cfg.t_max, m.cfg.torque_limit)
                out[i] = min(max(tau, -lim), lim)
        return out

    def update_measurement(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """The physics' state after a substep: what the encoders and current sensors will report."""
        q, qd, tau = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (q, qd, tau))
        with self._lock:
            for i, m in enumerate(self._motors):
                m.q, m.qd, m.tau = float(q[i]), float(qd[i]), float(tau[i])

    # --- test hooks that model real faults -----------------------------------------------------------------

    def inject_fault(self, name: str, status_code: int) -> None:
        """Latch a firmware fault (e.g. ``mit.STATUS_OVER_CURRENT``): torque off, reported in every reply."""
        if status_code not in mit.FAULT_CODES:
            raise ValueError(
                f"status 0x{status_code:X} is not a fault code; expected one of {sorted(mit.FAULT_CODES)}"
            )
        with self._lock:
            self._motor(name).status = status_code

    def set_silent(self, name: str, silent: bool = True) -> None:
        """Make a motor ignore the bus entirely (unplugged, wrong id, or a look-alike protocol)."""
        with self._lock:
            self._motor(name).silent = silent

    def swap_motor(self, name: str, **changes: Any) -> None:
        """Replace a motor by another on the same ids (``p_max=...``, ``t_max=...``): what its frames use and its
        RID 21-23 report change, as when a motor is exchanged while the bridge runs."""
        with self._lock:
            m = self._motor(name)
            m.cfg = dataclasses.replace(m.cfg, **changes)

    def set_control_mode(self, name: str, mode: int) -> None:
        """Put a motor in another control mode (RID 10): it then ignores MIT frames on its id, as a Damiao motor
        left in position-velocity mode by the vendor's tool does, but still answers register access."""
        with self._lock:
            self._motor(name).control_mode = int(mode)

    def set_registers_silent(self, name: str, silent: bool = True) -> None:
        """Make a motor ignore register reads and writes (firmware without register access, a look-alike) while
        it still answers commands."""
        with self._lock:
            self._motor(name).registers_silent = silent

    def set_registers_read_only(self, name: str, read_only: bool = True) -> None:
        """Make a motor answer register writes with its unchanged value (a write the firmware refuses)."""
        with self._lock:
            self._motor(name).registers_read_only = read_only

    def can_timeout_s(self, name: str) -> float:
        """The motor's CAN timeout now in effect (RID 9, s; 0 = off)."""
        with self._lock:
            return mit.can_timeout_seconds(self._motor(name).timeout_units)

    def status(self, name: str) -> int:
        with self._lock:
            return self._motor(name).status

    def last_command(self, name: str) -> mit.MitCommand:
        with self._lock:
            return self._motor(name).cmd

    def frame_counts(self, name: str) -> dict[str, int]:
        with self._lock:
            return dict(self._motor(name).frames)

    def zero_offset(self, name: str) -> float:
        with self._lock:
            return self._motor(name).offset

    def _motor(self, name: str) -> _Motor:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no simulated motor {name!r}; have {list(self._by_name)}") from None


class InertiaPlant:
    """The simplest physics behind a :class:`SimMotorBank`: per joint ``I qdd = tau - b qd``, no gravity.

    For dry runs of the bridge without MuJoCo (``nr3d-bridge --sim-motors``); the MuJoCo arm is the real sim.
    Its :meth:`clock` is the bank's clock. Semi-implicit Euler at ``dt``: stable for kp/I up to ~(1/dt)².
    """

    def __init__(
        self, q0: np.ndarray, inertia: float = 2e-3, damping: float = 0.01, dt: float = 0.002
    ) -> None:
        self.q = np.asarray(q0, dtype=np.float64).copy()  # (n_motors,)
        self.qd = np.zeros_like(self.q)
        self.inertia, self.damping, self.dt = inertia, damping, dt
        self.t = 0.0
        self.bank: SimMotorBank | None = None

    def clock(self) -> float:
        return self.t

    def attach(self, bank: SimMotorBank) -> None:
        self.bank = bank
        bank.update_measurement(self.q, self.qd, np.zeros_like(self.q))

    def step(self, duration: float) -> None:
        assert self.bank is not None, "attach a SimMotorBank first"
        for _ in range(max(1, round(duration / self.dt))):
            tau = self.bank.torques(self.q, self.qd)
            self.qd = self.qd + self.dt * (tau - self.damping * self.qd) / self.inertia
            self.q = self.q + self.dt * self.qd
            self.t += self.dt
            self.bank.update_measurement(self.q, self.qd, tau)

    def run_realtime(self, stop: threading.Event, period: float = 0.01) -> None:
        """Step in real time (in ``period`` chunks) until ``stop`` is set."""
        import time

        t0 = time.monotonic() - self.t
        while not stop.is_set():
            self.step(max(time.monotonic() - t0 - self.t, self.dt))
            stop.wait(period)
