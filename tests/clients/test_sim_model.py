"""The simulated arm's MJCF, physics contract with torque sources, and the real-time runner."""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest
from nr3d_clients.sim.arm_model import (
    JOINT_NAMES,
    JOINT_RANGES,
    TORQUE_LIMITS,
    ArmSceneConfig,
    build_mjcf,
    load_model,
)
from nr3d_clients.sim.env import KochSim, PDTorqueSource, RealtimeRunner

from nr3d_serve.errors import ConfigError, InputError


def test_mjcf_has_the_koch_joints_ranges_and_torque_motors():
    m = load_model(ArmSceneConfig(objects=("cube", "block", "eraser", "bin")))
    assert m.opt.timestep == pytest.approx(0.002)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    for name in JOINT_NAMES:
        j = m.joint(name)
        assert tuple(j.range) == pytest.approx(JOINT_RANGES[name])
        assert m.dof_armature[j.dofadr[0]] > 0 and m.dof_frictionloss[j.dofadr[0]] > 0
        a = m.actuator(name)
        assert a.trntype == mujoco.mjtTrn.mjTRN_JOINT and a.trnid[0] == j.id
        assert tuple(a.ctrlrange) == pytest.approx((-TORQUE_LIMITS[name], TORQUE_LIMITS[name]))
        assert a.gainprm[0] == pytest.approx(1.0) and a.biasprm[1] == 0  # a torque motor, not a servo
    for body in ("cube", "block", "eraser", "bin"):
        assert m.body(body).id > 0


def test_home_tool_point_matches_the_published_kinematics():
    sim = KochSim("touch_cube", image_size=(32, 40))
    # Published: ~(-0.213, 0.002, 0.168) in the arm frame; the base is yawed -90 deg so the arm faces +y.
    np.testing.assert_allclose(sim.tool_position(), [0.002, 0.213, 0.168], atol=2e-3)


def test_bad_scene_config_is_refused_with_the_value():
    with pytest.raises(ConfigError, match="torch"):
        ArmSceneConfig(objects=("torch",))
    bad = dict(TORQUE_LIMITS, elbow_flex=float("nan"))
    with pytest.raises(ConfigError, match="elbow_flex"):
        build_mjcf(ArmSceneConfig(torque_limits=bad))


class _Counting:
    """A torque source that commands a constant torque and records how often the physics asked."""

    def __init__(self, tau: np.ndarray) -> None:
        self.tau = tau
        self.calls = 0
        self.reported: list[np.ndarray] = []

    def torques(self, q, qd):
        self.calls += 1
        return self.tau

    def update_measurement(self, q, qd, tau):
        self.reported.append(tau)


def test_step_asks_the_torque_source_every_substep_and_clamps_to_the_motor_limits():
    src = _Counting(np.full(6, 50.0))  # far above every motor's limit
    sim = KochSim("touch_cube", image_size=(32, 40), torque_source=src)
    src.reported.clear()
    t0 = sim.clock()
    sim.step(0.1)
    assert src.calls == 50 and sim.clock() == pytest.approx(t0 + 0.1)
    applied = np.array(src.reported[-1])
    np.testing.assert_allclose(applied, [TORQUE_LIMITS[n] for n in JOINT_NAMES])


def test_control_ticks_stay_on_the_30hz_grid():
    sim = KochSim("touch_cube", image_size=(32, 40))
    t0 = sim.clock()
    for _ in range(90):
        sim.step(1 / 30)
    assert sim.clock() - t0 == pytest.approx(3.0, abs=1e-9)  # not 90 x 17 substeps = 3.06 s
    with pytest.raises(InputError, match="dt"):
        sim.step(float("nan"))


def test_garbage_torque_never_reaches_the_joints():
    sim = KochSim(
        "touch_cube", image_size=(32, 40), torque_source=_Counting(np.array([0, 0, np.nan, 0, 0, 0.0]))
    )
    q0 = sim.joint_positions()
    with pytest.raises(InputError, match="finite"):
        sim.step(0.01)
    np.testing.assert_array_equal(sim.joint_positions(), q0)


def test_a_garbage_teleport_is_refused_and_the_sim_keeps_running():
    # A NaN pose reached mj_forward and crashed the whole process (SIGSEGV in MuJoCo's collision code).
    sim = KochSim("touch_cube", image_size=(32, 40))
    q0 = sim.joint_positions()
    for bad in ([np.nan] * 6, [0.1] * 5, [0, 0, np.inf, 0, 0, 0]):
        with pytest.raises(InputError, match="6 finite joint angles"):
            sim.set_joint_positions(np.array(bad))
    np.testing.assert_array_equal(sim.joint_positions(), q0)
    sim.set_joint_positions(np.full(6, 0.1))
    sim.step(0.01)
    assert np.all(np.isfinite(sim.joint_positions()))
    sim.close()


def test_pd_source_tracks_a_joint_target_with_realistic_torques():
    src = PDTorqueSource()
    sim = KochSim("touch_cube", image_size=(32, 40), torque_source=src)
    target = np.array([0.4, 0.2, -0.3, -0.5, 0.3, -0.5])  # in free air, above the table
    src.set_target(target)
    sim.step(1.5)
    np.testing.assert_allclose(sim.joint_positions(), target, atol=0.03)
    with pytest.raises(InputError):
        src.set_target(np.array([0.0, np.inf, 0, 0, 0, 0]))


def test_a_limp_arm_falls_under_gravity():
    # Zero torque: the arm must sag from home (the physics is not secretly position-controlled).
    sim = KochSim("touch_cube", image_size=(32, 40), torque_source=_Counting(np.zeros(6)))
    z0 = sim.tool_position()[2]
    sim.step(0.5)
    assert sim.tool_position()[2] < z0 - 0.03


def test_realtime_runner_never_runs_ahead_of_the_wall_clock():
    sim = KochSim("touch_cube", image_size=(32, 40))
    runner = RealtimeRunner(sim)
    t_sim0, t_wall0 = sim.clock(), time.monotonic()
    with runner:
        time.sleep(0.3)
        with runner.lock:  # renders under the lock see a consistent state while physics runs
            img = sim.render("front")
    advanced, wall = sim.clock() - t_sim0, time.monotonic() - t_wall0
    assert img.shape == (32, 40, 3)
    assert 0.0 < advanced <= wall + 0.01
    with pytest.raises(ConfigError):
        RealtimeRunner(sim, rate=float("nan"))


def test_realtime_runner_reports_a_physics_error_from_its_thread():
    sim = KochSim("touch_cube", image_size=(32, 40), torque_source=_Counting(np.full(6, np.nan)))
    runner = RealtimeRunner(sim).start()
    time.sleep(0.1)
    with pytest.raises(InputError, match="finite"):
        runner.stop()
