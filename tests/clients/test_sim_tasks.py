"""Tasks (seeded layouts, success checks, splits), the scripted expert, and the gripper holding a cube."""

from __future__ import annotations

import math

import numpy as np
import pytest
from nr3d_clients.sim.arm_model import (
    BIN_HEIGHT,
    BLOCK_HALF,
    CUBE_HALF,
    ERASER_HALF,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
)
from nr3d_clients.sim.env import KochSim, PDTorqueSource
from nr3d_clients.sim.expert import IKSolver, jaw_yaw_for, top_down_rotation
from nr3d_clients.sim.recorder import PDDrive, run_expert_episode
from nr3d_clients.sim.tasks import (
    EVAL_SEED_OFFSET,
    TASKS,
    TOUCH_DIST,
    _gripper_touches,
    arm_azimuth,
    episode_seed,
    get_task,
)

from nr3d_serve.errors import ConfigError

TASK_OBJECTS = {"touch_cube": "cube", "stack_cube": "cube", "place_in_bin": "eraser"}


@pytest.fixture(scope="module")
def sims():
    out = {t: KochSim(t, image_size=(32, 40)) for t in TASKS}
    yield out
    for s in out.values():
        s.close()


def _layout(sim: KochSim) -> np.ndarray:
    names = [sim.model.body(i).name for i in range(sim.model.nbody)]
    return np.concatenate([sim.object_pose(n)[0] for n in names if n in ("cube", "block", "eraser", "bin")])


@pytest.mark.parametrize("task", sorted(TASKS))
def test_reset_is_reproducible_per_seed_and_differs_across_seeds(sims, task):
    sim = sims[task]
    a = (sim.reset(task, 7), _layout(sim))
    sim.step(0.2)  # whatever happened in between
    b = (sim.reset(task, 7), _layout(sim))
    sim.reset(task, 8)
    c = _layout(sim)
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    assert np.abs(a[1] - c).max() > 0.005
    assert not get_task(task).success(sim)  # nothing is solved at reset


@pytest.mark.parametrize("task", sorted(TASKS))
def test_layouts_rest_on_the_table_and_clear_of_the_arm(sims, task):
    sim = sims[task]
    for seed in range(10):
        sim.reset(task, seed)
        before = _layout(sim)
        sim.step(0.3)  # an object placed inside another (or the base) would be thrown out
        np.testing.assert_allclose(_layout(sim), before, atol=2e-3)


def test_eval_split_uses_seeds_disjoint_from_training():
    train = {episode_seed("train", i) for i in range(500)}
    ev = {episode_seed("eval", i) for i in range(500)}
    assert not train & ev and min(ev) >= EVAL_SEED_OFFSET
    # a base seed moves both splits (nr3d-sim eval --seed 5 scores other layouts than --seed 0)
    assert (episode_seed("train", 3, 5), episode_seed("eval", 3, 5)) == (8, EVAL_SEED_OFFSET + 8)
    with pytest.raises(ConfigError, match="split"):
        episode_seed("test", 0)
    with pytest.raises(ConfigError, match="unknown task 'juggle'"):
        get_task("juggle")


def test_seeds_that_would_leave_their_split_are_refused():
    # A training base seed near the offset would record the very layouts `nr3d-sim eval --seed 0` scores.
    assert episode_seed("train", 9, EVAL_SEED_OFFSET - 10) == EVAL_SEED_OFFSET - 1
    with pytest.raises(ConfigError, match="would reach the evaluation split"):
        episode_seed("train", 10, EVAL_SEED_OFFSET - 10)
    # A negative eval base seed would land evaluation episodes on training seeds 0, 1, ...
    with pytest.raises(ConfigError, match="base seed must be an integer >= 0, got -1000000"):
        episode_seed("eval", 0, -EVAL_SEED_OFFSET)
    with pytest.raises(ConfigError, match="episode index"):
        episode_seed("train", -1, 5)


def test_reset_refuses_a_negative_seed_with_a_clear_error(sims):
    with pytest.raises(ConfigError, match="seed must be an integer >= 0, got -3"):
        sims["touch_cube"].reset("touch_cube", -3)


def test_time_limits_convert_to_control_ticks():
    assert get_task("touch_cube").max_ticks(30.0) == round(get_task("touch_cube").time_limit_s * 30)
    assert get_task("stack_cube").max_ticks(12.3) == 197  # 196.8 ticks: the whole time limit, rounded up


@pytest.mark.parametrize("task", sorted(TASKS))
def test_scripted_expert_succeeds(sims, task):
    sim = sims[task]
    drive = PDDrive(sim)
    for seed in (0, 1):
        sim.reset(task, seed)
        assert run_expert_episode(sim, drive), f"{task} seed {seed}"


def test_success_requires_the_goal_not_just_any_motion(sims):
    # Stack: the cube lifted and dropped next to the block is not a stack.
    sim = sims["stack_cube"]
    sim.reset("stack_cube", 3)
    block, _ = sim.object_pose("block")
    adr = sim.model.joint("cube_free").qposadr[0]
    sim.data.qpos[adr : adr + 3] = [block[0] + 0.12, block[1], CUBE_HALF]
    sim.set_joint_positions(np.zeros(6))
    sim.step(0.1)
    assert not get_task("stack_cube").success(sim)
    sim.data.qpos[adr : adr + 3] = [block[0], block[1], 2 * block[2] + CUBE_HALF + 0.001]
    sim.set_joint_positions(np.zeros(6))
    sim.step(0.3)
    assert get_task("stack_cube").success(sim)


def _grasp_and_lift(grip_while_lifting: float) -> tuple[float, float]:
    src = PDTorqueSource()
    sim = KochSim("touch_cube", image_size=(32, 40), torque_source=src)
    sim.reset("touch_cube", 2)
    cube, _ = sim.object_pose("cube")
    ik = IKSolver(sim.model)
    rot = top_down_rotation(jaw_yaw_for(0.0, arm_azimuth(cube)))
    q = sim.joint_positions()

    def go(z: float, grip: float, seconds: float) -> None:
        nonlocal q
        q, err = ik.solve(np.array([cube[0], cube[1], z]), rot, q)
        assert err < 0.005
        q[5] = grip
        src.set_target(q)
        sim.step(seconds)

    adr = sim.model.joint("cube_free").qposadr[0]
    sim.data.qpos[adr + 3 : adr + 7] = [1, 0, 0, 0]  # square to the jaws
    go(0.08, GRIPPER_OPEN, 1.0)
    go(CUBE_HALF, GRIPPER_OPEN, 1.0)
    go(CUBE_HALF, GRIPPER_CLOSED, 0.6)
    go(0.08, grip_while_lifting, 1.0)
    sim.step(2.0)  # hold it up there
    z_cube = float(sim.object_pose("cube")[0][2])
    z_tool = float(sim.tool_position()[2])
    sim.close()
    return z_cube, z_tool


def test_gripper_holds_a_lifted_cube():
    z_cube, z_tool = _grasp_and_lift(GRIPPER_CLOSED)
    assert z_cube > 0.06 and abs(z_cube - z_tool) < 0.015
    # Control: opening the jaws before lifting leaves the cube on the table.
    z_cube_open, _ = _grasp_and_lift(GRIPPER_OPEN)
    assert z_cube_open == pytest.approx(CUBE_HALF, abs=0.003)


def _put(sim: KochSim, name: str, pos, quat) -> None:
    adr = sim.model.joint(f"{name}_free").qposadr[0]
    sim.data.qpos[adr : adr + 3] = pos
    sim.data.qpos[adr + 3 : adr + 7] = quat


def test_a_cube_beside_a_tipped_over_block_is_not_a_stack(sims):
    sim = sims["stack_cube"]
    sim.reset("stack_cube", 3)
    # The block knocked onto its long side: its local z now points along world -y, its top face looks sideways.
    tipped = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]
    _put(sim, "block", [0.0, 0.15, BLOCK_HALF[1]], tipped)
    # The cube on the table next to it, 3 cm from the block's centre along that local z.
    _put(sim, "cube", [0.0, 0.15 - BLOCK_HALF[2] - CUBE_HALF, CUBE_HALF], [1.0, 0.0, 0.0, 0.0])
    sim.set_joint_positions(np.zeros(6))
    sim.step(0.3)
    assert not get_task("stack_cube").success(sim)
    # The cube resting on the tipped block's face that now looks up is on top of the block.
    _put(sim, "cube", [0.0, 0.15, 2 * BLOCK_HALF[1] + CUBE_HALF + 0.001], [1.0, 0.0, 0.0, 0.0])
    sim.set_joint_positions(np.zeros(6))
    sim.step(0.3)
    assert get_task("stack_cube").success(sim)


def test_success_is_judged_on_one_physics_state(sims, monkeypatch):
    """The real-time runner steps the sim in its own thread: a step must not land between the success check's
    reads (cube pose, block pose, contacts), or the check mixes two physics states."""
    import threading

    sim = sims["stack_cube"]
    sim.reset("stack_cube", 3)
    t_before = sim.clock()
    stepped_inside: list[bool] = []
    physics: list[threading.Thread] = []
    real_pose = sim.object_pose

    def pose_then_let_physics_run(name: str):
        out = real_pose(name)
        if not stepped_inside:  # after the check's first read, a physics thread tries to step
            t = threading.Thread(target=sim.step, args=(0.01,))
            t.start()
            t.join(0.3)
            stepped_inside.append(not t.is_alive())
            physics.append(t)
        return out

    monkeypatch.setattr(sim, "object_pose", pose_then_let_physics_run)
    assert get_task("stack_cube").success(sim) is False
    physics[0].join(5)
    assert stepped_inside == [False]  # the step waited for the whole check
    assert sim.clock() > t_before  # ... and then ran


def test_a_cube_tumbling_across_the_block_is_not_a_stack(sims):
    """Closed-loop eval stops at the first tick the check holds: a cube sliding over the block's top and off its far
    edge passes through the stacked pose and must not count while it moves."""
    sim = sims["stack_cube"]
    sim.reset("stack_cube", 3)
    sim.set_joint_positions(np.zeros(6))
    block, _ = sim.object_pose("block")
    adr = sim.model.joint("cube_free").qposadr[0]
    vadr = sim.model.joint("cube_free").dofadr[0]
    above = 2 * BLOCK_HALF[2] + CUBE_HALF + 0.02  # just over the block's top, 6 cm short of its centre
    sim.data.qpos[adr : adr + 7] = [block[0] - 0.06, block[1], above, 1, 0, 0, 0]
    sim.data.qvel[vadr : vadr + 6] = [0.9, 0.0, 0.3, 0.0, 0.0, 0.0]  # tossed across the block
    task = get_task("stack_cube")
    judged = []
    for _ in range(30):
        sim.step(1 / 30)
        judged.append(task.success(sim))
    assert sim.object_pose("cube")[0][2] == pytest.approx(CUBE_HALF, abs=0.002)  # it ended on the table
    assert not any(judged), [i for i, ok in enumerate(judged) if ok]


def _judge(sim: KochSim, task: str, poses: dict[str, list[float]], q: np.ndarray | None = None) -> bool:
    """Success of ``task`` on one still physics state: objects at ``poses`` (upright, at rest), the arm at ``q``
    (default: its zero pose, clear of the table's objects); contacts are those of that state."""
    for name, pos in poses.items():
        _put(sim, name, pos, [1.0, 0.0, 0.0, 0.0])
        vadr = sim.model.joint(f"{name}_free").dofadr[0]
        sim.data.qvel[vadr : vadr + 6] = 0.0
    sim.set_joint_positions(np.zeros(6) if q is None else q)  # mj_forward: poses and contacts of this state
    return get_task(task).success(sim)


def _closed_on(sim: KochSim, target: np.ndarray) -> np.ndarray:
    """Joint angles with the jaws top-down at ``target`` and closed (on an object there)."""
    rot = top_down_rotation(jaw_yaw_for(0.0, arm_azimuth(target)))
    q, err = IKSolver(sim.model).solve(target, rot, sim.joint_positions())
    assert err < 0.005
    q[5] = GRIPPER_CLOSED
    return q


def test_a_stack_is_the_cube_resting_on_the_blocks_top_and_let_go(sims):
    sim = sims["stack_cube"]
    sim.reset("stack_cube", 3)
    block, top = np.array([0.0, 0.15, BLOCK_HALF[2]]), 2 * BLOCK_HALF[2]
    on_top = block + np.array([0.0, 0.0, BLOCK_HALF[2] + CUBE_HALF])
    assert _judge(sim, "stack_cube", {"block": block, "cube": on_top})
    # level with the top face but beside the block, or still 2 cm above it: not on it
    beside = [block[0] + BLOCK_HALF[0] + CUBE_HALF + 0.01, block[1], top + CUBE_HALF]
    assert not _judge(sim, "stack_cube", {"block": block, "cube": beside})
    assert not _judge(sim, "stack_cube", {"block": block, "cube": on_top + np.array([0.0, 0.0, 0.02])})
    # the block stacked onto the cube is the other task
    cube = [block[0], block[1], CUBE_HALF]
    assert not _judge(
        sim, "stack_cube", {"cube": cube, "block": [block[0], block[1], 2 * CUBE_HALF + BLOCK_HALF[2]]}
    )
    # still in the closed jaws: not yet stacked
    assert not _judge(sim, "stack_cube", {"block": block, "cube": on_top}, _closed_on(sim, on_top))


def test_place_in_bin_needs_the_eraser_inside_below_the_rim_and_let_go(sims):
    sim = sims["place_in_bin"]
    sim.reset("place_in_bin", 3)
    bin_pos, _ = sim.object_pose("bin")
    inside = bin_pos + np.array([0.0, 0.0, ERASER_HALF[2] + 0.004])
    assert _judge(sim, "place_in_bin", {"eraser": inside})
    assert not _judge(
        sim, "place_in_bin", {"eraser": bin_pos + np.array([0.0, 0.08, ERASER_HALF[2]])}
    )  # beside it in y
    assert not _judge(
        sim, "place_in_bin", {"eraser": bin_pos + np.array([0.08, 0.0, ERASER_HALF[2]])}
    )  # ... in x
    assert not _judge(
        sim, "place_in_bin", {"eraser": bin_pos + np.array([0.0, 0.0, BIN_HEIGHT + 0.03])}
    )  # above it
    assert not _judge(sim, "place_in_bin", {"eraser": inside}, _closed_on(sim, inside))  # still held


def test_a_touch_is_contact_with_the_gripper_or_the_tool_point_within_two_cm(sims):
    """Either alone counts: open jaws around the cube's top (no contact, the tool point about 1.85 cm from its
    centre), or a jaw against its side (the tool point about 3.1 cm off); open jaws 2.5 cm above its centre
    (neither) do not. ``_closed_on`` only solves the top-down pose here: the jaws are opened after it."""
    sim = sims["touch_cube"]
    sim.reset("touch_cube", 3)
    cube = np.array([0.0, 0.15, CUBE_HALF])

    def judged(offset: list[float]) -> tuple[bool, float, bool]:
        q = _closed_on(sim, cube + np.array(offset))
        q[5] = GRIPPER_OPEN
        ok = _judge(sim, "touch_cube", {"cube": cube}, q)
        dist = float(np.linalg.norm(sim.tool_position() - sim.object_pose("cube")[0]))
        return ok, dist, _gripper_touches(sim, "cube")

    ok, dist, contact = judged([0.0, 0.0, 0.019])
    assert dist < TOUCH_DIST and not contact and ok  # by distance alone
    ok, dist, contact = judged([0.03, 0.0, 0.01])
    assert dist > TOUCH_DIST and contact and ok  # by contact alone
    ok, dist, contact = judged([0.0, 0.0, 0.025])
    assert dist > TOUCH_DIST and not contact and not ok  # neither
