"""SimMotorBank on a python-can virtual bus, driven by a trivial plant (one inertia per joint)."""

from __future__ import annotations

import itertools

import can
import numpy as np
import pytest
from nr3d_clients.motors import mit
from nr3d_clients.sim.can_motors import SimMotorBank, SimMotorConfig

from nr3d_serve.errors import ConfigError

_channels = itertools.count()
LIM = mit.MitLimits(12.5, 30.0, 10.0)


class Rig:
    """Two motors on a virtual bus, a host bus to talk to them, and a minimal plant: I qdd = tau - b qd."""

    def __init__(self, can_timeout_s: float = 0.1):
        ch = f"motors-{next(_channels)}"
        self.t = 0.0
        self.host = can.Bus(interface="virtual", channel=ch, ignore_config=True)
        self.motor_bus = can.Bus(interface="virtual", channel=ch, ignore_config=True)
        cfgs = [
            SimMotorConfig("a", 1, 0x11, torque_limit=1.4, can_timeout_s=can_timeout_s),
            SimMotorConfig("b", 2, 0x12, torque_limit=0.5, can_timeout_s=can_timeout_s),
        ]
        self.bank = SimMotorBank(self.motor_bus, cfgs, clock=lambda: self.t)
        self.bank.start()
        self.q = np.zeros(2)
        self.qd = np.zeros(2)

    def close(self):
        self.bank.stop()
        self.host.shutdown()
        self.motor_bus.shutdown()

    def step(self, duration: float, dt: float = 0.002, inertia: float = 2e-3, damping: float = 0.01):
        for _ in range(round(duration / dt)):
            tau = self.bank.torques(self.q, self.qd)
            self.qd = self.qd + dt * (tau - damping * self.qd) / inertia
            self.q = self.q + dt * self.qd
            self.t += dt
            self.bank.update_measurement(self.q, self.qd, tau)

    def send(self, can_id: int, data: bytes) -> mit.MotorReply | None:
        self.host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        msg = self.host.recv(timeout=0.5)
        if msg is None:
            return None
        assert msg.arbitration_id == 0x10 + can_id
        return mit.unpack_damiao_reply(msg.data, LIM)

    def command(self, can_id: int, **kw) -> mit.MotorReply | None:
        return self.send(can_id, mit.pack_command(mit.MitCommand(**kw), LIM)[0])


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_answers_every_frame_with_its_state_and_is_disabled_at_power_on(rig):
    rig.q[:] = [0.25, -0.4]
    rig.step(0.002)
    r = rig.command(1)
    assert r is not None and r.motor_id == 1 and r.status == mit.STATUS_DISABLED
    assert r.p == pytest.approx(rig.q[0], abs=1e-3)
    r2 = rig.command(2)
    assert r2.motor_id == 2 and r2.p == pytest.approx(rig.q[1], abs=1e-3)
    rig.host.send(
        can.Message(arbitration_id=mit.REGISTER_ID, data=mit.refresh_request(2), is_extended_id=False)
    )
    reg = rig.host.recv(timeout=0.5)
    assert reg.arbitration_id == 0x12 and mit.unpack_damiao_reply(reg.data, LIM).motor_id == 2


def test_disabled_motor_applies_no_torque_then_enable_runs_the_last_command(rig):
    # The "kick" hazard, modelled: a command received while disabled is executed on enable.
    rig.command(1, p=1.0, kp=5.0, kd=0.1)
    np.testing.assert_array_equal(rig.bank.torques(rig.q, rig.qd), 0.0)
    assert rig.send(1, mit.ENABLE).status == mit.STATUS_ENABLED
    tau = rig.bank.torques(rig.q, rig.qd)
    assert tau[0] == pytest.approx(1.4)  # 5 N·m/rad * 1 rad, clamped to this joint's 1.4 N·m
    assert tau[1] == 0.0  # motor b was never enabled
    assert rig.send(1, mit.DISABLE).status == mit.STATUS_DISABLED
    assert rig.bank.torques(rig.q, rig.qd)[0] == 0.0


def test_mit_law_and_torque_limit(rig):
    rig.send(1, mit.ENABLE)
    rig.send(2, mit.ENABLE)
    rig.command(1, p=0.1, v=0.5, kp=4.0, kd=0.2, tau=0.05)
    rig.command(2, p=-2.0, kp=10.0)
    q, qd = np.array([0.02, 0.3]), np.array([0.1, 0.0])
    tau = rig.bank.torques(q, qd)
    cmd = rig.bank.last_command("a")  # the decoded (quantised) command
    expected = cmd.kp * (cmd.p - 0.02) + cmd.kd * (cmd.v - 0.1) + cmd.tau
    assert tau[0] == pytest.approx(expected)
    # kp's quantum is 500/4095 = 0.12 N·m/rad, so the decoded kp of 4 is 3.91: ~0.015 N·m less here.
    assert expected == pytest.approx(4 * 0.08 + 0.2 * 0.4 + 0.05, abs=0.03)
    assert tau[1] == pytest.approx(-0.5)  # 10 * (-2.3) saturates at the XL330-class 0.5 N·m


def test_plant_settles_at_the_commanded_position(rig):
    for cid in (1, 2):
        rig.send(cid, mit.ENABLE)
    for _ in range(30):  # 30 Hz commands for 1 s of sim time
        rig.command(1, p=0.8, kp=8.0, kd=0.2)
        rig.command(2, p=-0.3, kp=4.0, kd=0.1)
        rig.step(1 / 30)
    np.testing.assert_allclose(rig.q, [0.8, -0.3], atol=0.01)
    r = rig.command(1, p=0.8, kp=8.0, kd=0.2)
    assert r.p == pytest.approx(0.8, abs=0.01) and abs(r.v) < 0.05


def test_set_zero_makes_the_present_position_zero(rig):
    rig.q[:] = [0.7, 0.0]
    rig.step(0.002)
    assert rig.send(1, mit.SET_ZERO).p == pytest.approx(0.0, abs=1e-3)
    rig.send(1, mit.ENABLE)
    for _ in range(15):
        rig.command(1, p=0.0, kp=8.0, kd=0.2)  # hold the new zero: physics stays at 0.7
        rig.step(1 / 30)
    assert rig.q[0] == pytest.approx(0.7, abs=0.01)
    assert rig.command(1, p=0.0, kp=8.0, kd=0.2).p == pytest.approx(0.0, abs=0.01)


def test_can_timeout_reports_status_d_and_turns_torque_off(rig):
    rig.send(1, mit.ENABLE)
    rig.command(1, p=1.0, kp=5.0)
    rig.step(0.05)
    assert rig.bank.status("a") == mit.STATUS_ENABLED  # 50 ms < 100 ms timeout
    rig.step(0.1)  # no command for 150 ms of sim time
    assert rig.bank.status("a") == mit.STATUS_COMM_LOST
    assert rig.bank.torques(rig.q, rig.qd)[0] == 0.0
    assert rig.command(1, p=1.0, kp=5.0).status == mit.STATUS_COMM_LOST  # latched
    assert rig.send(1, mit.ENABLE).status == mit.STATUS_COMM_LOST  # enable alone does not clear it
    assert rig.send(1, mit.CLEAR_ERROR).status == mit.STATUS_DISABLED
    assert rig.send(1, mit.ENABLE).status == mit.STATUS_ENABLED


def test_injected_fault_latches_and_silent_motor_never_answers(rig):
    rig.send(2, mit.ENABLE)
    rig.command(2, p=1.0, kp=5.0)
    rig.bank.inject_fault("b", mit.STATUS_OVER_CURRENT)
    assert rig.bank.torques(rig.q, rig.qd)[1] == 0.0
    assert rig.command(2, p=1.0, kp=5.0).status == mit.STATUS_OVER_CURRENT
    assert rig.send(2, mit.ENABLE).status == mit.STATUS_OVER_CURRENT
    rig.bank.set_silent("a")
    assert rig.command(1) is None
    assert rig.bank.frame_counts("a")["command"] == 0
    with pytest.raises(ValueError, match="not a fault code"):
        rig.bank.inject_fault("a", mit.STATUS_ENABLED)


def test_invalid_sim_motor_config_is_refused():
    with pytest.raises(ConfigError, match=r"torque_limit=-0\.5"):
        SimMotorConfig("x", 1, 0x11, torque_limit=-0.5)
    with pytest.raises(ConfigError, match="nan"):
        SimMotorConfig("x", 1, 0x11, can_timeout_s=float("nan"))


def _register(rig: Rig, data: bytes) -> bytes | None:
    rig.host.send(can.Message(arbitration_id=mit.REGISTER_ID, data=data, is_extended_id=False))
    msg = rig.host.recv(timeout=0.2)
    return None if msg is None else bytes(msg.data)


def test_can_timeout_register_reads_and_writes_change_the_timeout_at_once(rig):
    read_a = mit.register_read_request(1, mit.RID_CAN_TIMEOUT)
    assert mit.parse_register_reply(_register(rig, read_a), 1, mit.OP_READ, 9) == 2000  # power-on 0.1 s
    assert rig.bank.can_timeout_s("a") == pytest.approx(0.1)
    rig.send(1, mit.ENABLE)
    rig.command(1, p=1.0, kp=5.0)
    # Written while enabled (Damiao allows it): the echo carries the new value, which acts at once.
    echo = _register(rig, mit.register_write_request(1, mit.RID_CAN_TIMEOUT, 6000))  # 0.3 s
    assert mit.parse_register_reply(echo, 1, mit.OP_WRITE, 9) == 6000
    assert rig.bank.can_timeout_s("a") == pytest.approx(0.3) and rig.bank.can_timeout_s("b") == pytest.approx(
        0.1
    )
    assert mit.parse_register_reply(_register(rig, read_a), 1, mit.OP_READ, 9) == 6000
    rig.step(0.25)  # longer than the power-on 0.1 s, shorter than the written 0.3 s
    assert rig.bank.status("a") == mit.STATUS_ENABLED
    rig.step(0.1)
    assert rig.bank.status("a") == mit.STATUS_COMM_LOST
    # Shortened while enabled: trips on the next physics step once the new window has passed.
    rig.send(1, mit.CLEAR_ERROR)
    rig.send(1, mit.ENABLE)
    rig.step(0.05)
    _register(rig, mit.register_write_request(1, mit.RID_CAN_TIMEOUT, 200))  # 10 ms
    rig.step(0.002)
    assert rig.bank.status("a") == mit.STATUS_COMM_LOST
    assert (
        rig.bank.frame_counts("a")["register_write"] == 2 and rig.bank.frame_counts("a")["register_read"] == 2
    )


def test_other_registers_save_and_malformed_register_frames_get_no_reply(rig):
    assert _register(rig, mit.register_read_request(1, 11)) is None  # RID 11 (damping): not modelled
    # RID 10 (control mode) is modelled for reads: MIT, or what set_control_mode chose
    assert _register(rig, mit.register_read_request(1, 10)) == mit.pack_register_reply(1, mit.OP_READ, 10, 1)
    assert _register(rig, mit.register_write_request(1, 10, 2)) is None  # writes to it are not modelled
    assert _register(rig, bytes([1, 0, mit.OP_SAVE, 0, 0, 0, 0, 0])) is None  # save to flash: not modelled
    assert _register(rig, mit.register_write_request(1, 9, 5)[:6]) is None  # a short write is refused
    assert (
        rig.bank.can_timeout_s("a") == pytest.approx(0.1) and "6-byte register write" in rig.bank.errors[-1]
    )
    assert _register(rig, mit.register_write_request(7, 9, 5)) is None  # no motor 7
    rig.bank.set_registers_silent("b")
    assert _register(rig, mit.register_write_request(2, 9, 5)) is None
    assert rig.bank.can_timeout_s("b") == pytest.approx(0.1)
    rig.bank.set_registers_read_only("a")
    echo = _register(rig, mit.register_write_request(1, 9, 5))
    assert mit.parse_register_reply(echo, 1, mit.OP_WRITE, 9) == 2000  # the value it kept
    assert rig.command(2).motor_id == 2  # still answers commands


def test_a_written_zero_turns_the_sim_timeout_off(rig):
    _register(rig, mit.register_write_request(1, mit.RID_CAN_TIMEOUT, 0))
    rig.send(1, mit.ENABLE)
    rig.step(1.0)
    assert rig.bank.status("a") == mit.STATUS_ENABLED
