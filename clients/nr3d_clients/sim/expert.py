"""The scripted expert: privileged object poses -> tool waypoints -> damped least-squares IK -> joint targets.

IK: damped least squares on MuJoCo's Jacobian of the tool site (``mj_jacSite``), dq = J^T (J J^T + λ² I)^-1 e
with λ = 0.15 (the DLS step of others' Koch IK), on the tool position and a top-down orientation (approach axis
straight down, jaws closing along a chosen horizontal direction), clamped to the joint ranges. The expert runs at
the 30 Hz control rate and emits one joint target vector per tick; the arm follows it through whatever drives the
motors (the PD torque source, or the CAN bridge and the simulated motor firmware).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from nr3d_clients.sim.arm_model import (
    BIN_HEIGHT,
    BLOCK_HALF,
    CUBE_HALF,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    JAW_BELOW_TOOL,
    JOINT_NAMES,
    JOINT_RANGES,
    TOOL_SITE,
)
from nr3d_clients.sim.env import KochSim
from nr3d_clients.sim.tasks import arm_azimuth, yaw_of
from nr3d_serve.errors import ConfigError

CONTROL_HZ = 30.0
_ARM = slice(0, 5)  # the five arm joints; the gripper is commanded directly


def top_down_rotation(jaw_yaw: float) -> np.ndarray:
    """Tool frame (columns x, y, z) pointing straight down, its x (the jaw-closing axis) at ``jaw_yaw`` in xy."""
    x = np.array([math.cos(jaw_yaw), math.sin(jaw_yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class IKConfig:
    damping: float = 0.15
    step: float = 0.5
    iterations: int = 60
    pos_tol: float = 0.001  # m
    rot_weight: float = 0.3  # orientation error (rad) weighed against position (m) in the stacked residual

    def __post_init__(self) -> None:
        if not (self.damping > 0 and 0 < self.step <= 1 and self.iterations > 0 and self.pos_tol > 0):
            raise ConfigError(f"bad IK config {self}")


class IKSolver:
    """Position + orientation DLS on a private MjData copy, so solving never disturbs the simulation."""

    def __init__(self, model: mujoco.MjModel, config: IKConfig | None = None) -> None:
        self.model = model
        self.cfg = config or IKConfig()
        self.data = mujoco.MjData(model)
        self.site = model.site(TOOL_SITE).id
        self.qadr = np.array([model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self.dadr = np.array([model.joint(n).dofadr[0] for n in JOINT_NAMES])[_ARM]
        self.lo = np.array([JOINT_RANGES[n][0] for n in JOINT_NAMES])
        self.hi = np.array([JOINT_RANGES[n][1] for n in JOINT_NAMES])
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def solve(self, pos: np.ndarray, rot: np.ndarray | None, q0: np.ndarray) -> tuple[np.ndarray, float]:
        """Joint vector (gripper copied from ``q0``) reaching ``pos`` (and ``rot`` if given); returns (q, error m)."""
        m, d, cfg = self.model, self.data, self.cfg
        q = np.clip(np.array(q0, dtype=float), self.lo, self.hi)
        err_pos = np.inf
        for _ in range(cfg.iterations):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            e_p = pos - d.site_xpos[self.site]
            err_pos = float(np.linalg.norm(e_p))
            mujoco.mj_jacSite(m, d, self._jp, self._jr, self.site)
            if rot is None:
                e, jac = e_p, self._jp[:, self.dadr]
            else:
                r = d.site_xmat[self.site].reshape(3, 3)
                # Rotation error as a small axis-angle vector: 0.5 Σ r_i × r*_i over the frame's axes.
                e_r = 0.5 * sum(np.cross(r[:, i], rot[:, i]) for i in range(3))
                if err_pos < cfg.pos_tol and np.linalg.norm(e_r) < 0.01:
                    break
                e = np.concatenate([e_p, cfg.rot_weight * e_r])
                jac = np.vstack([self._jp[:, self.dadr], cfg.rot_weight * self._jr[:, self.dadr]])
            if rot is None and err_pos < cfg.pos_tol:
                break
            # (J J^T + λ² I)^-1 e, then J^T: the damped least-squares step.
            dq = jac.T @ np.linalg.solve(jac @ jac.T + cfg.damping**2 * np.eye(len(e)), e)
            q[_ARM] = np.clip(q[_ARM] + cfg.step * dq, self.lo[_ARM], self.hi[_ARM])
        return q, err_pos

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool position and rotation at joint vector ``q``."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()


@dataclass(frozen=True)
class Waypoint:
    """Move the tool to ``pos`` (jaws at ``yaw``) at ``speed`` m/s, gripper at ``grip``, then wait ``hold`` s."""

    pos: tuple[float, float, float]
    yaw: float
    grip: float
    speed: float = 0.12
    hold: float = 0.0


def pick_place_waypoints(
    obj_pos: np.ndarray,
    obj_yaw: float,
    grasp_z: float,
    place_xy: np.ndarray,
    release_z: float,
    place_yaw: float | None = None,
    lift_z: float = 0.11,
) -> list[Waypoint]:
    """Pre-grasp above, descend, close, lift, move, lower, open, retreat (the script of stack and place)."""
    ox, oy = float(obj_pos[0]), float(obj_pos[1])
    px, py = float(place_xy[0]), float(place_xy[1])
    yaw2 = obj_yaw if place_yaw is None else place_yaw
    return [
        Waypoint((ox, oy, lift_z), obj_yaw, GRIPPER_OPEN, speed=0.15, hold=0.2),
        Waypoint((ox, oy, grasp_z), obj_yaw, GRIPPER_OPEN, speed=0.08, hold=0.25),
        Waypoint((ox, oy, grasp_z), obj_yaw, GRIPPER_CLOSED, hold=0.5),
        Waypoint((ox, oy, lift_z), obj_yaw, GRIPPER_CLOSED, speed=0.08, hold=0.1),
        Waypoint((px, py, lift_z), yaw2, GRIPPER_CLOSED, speed=0.12, hold=0.2),
        Waypoint((px, py, release_z), yaw2, GRIPPER_CLOSED, speed=0.06, hold=0.3),
        Waypoint((px, py, release_z), yaw2, GRIPPER_OPEN, hold=0.4),
        # Retreat straight up until the open jaws clear the released object's top.
        Waypoint((px, py, max(lift_z, release_z + 0.035)), yaw2, GRIPPER_OPEN, speed=0.1, hold=0.3),
    ]


def grasp_z_for(center_z: float) -> float:
    """Tool height for grasping an object at ``center_z``: its centre, but the jaw tips clear the table by 3 mm."""
    return max(center_z, JAW_BELOW_TOOL + 0.003)


def jaw_yaw_for(obj_yaw: float, arm_azimuth: float, symmetry: int = 4) -> float:
    """Of the object's ``symmetry`` equivalent grip directions, the jaw yaw nearest the arm's zero-roll one.

    With the wrist at zero roll and the tool pointing down, the jaws close along the arm's azimuth - 90 deg; picking
    the nearest equivalent direction keeps the wrist roll small.
    """
    natural = arm_azimuth - math.pi / 2
    cands = [obj_yaw + k * 2 * math.pi / symmetry for k in range(symmetry)]
    return min(cands, key=lambda c: abs(math.remainder(c - natural, 2 * math.pi))) % (2 * math.pi)


class ScriptedExpert:
    """Follows a list of waypoints at 30 Hz; ``act()`` returns the next joint target (6,) and advances a tick."""

    def __init__(
        self,
        sim: KochSim,
        waypoints: Sequence[Waypoint],
        control_hz: float = CONTROL_HZ,
        max_joint_speed: float = 1.8,
    ) -> None:
        if not waypoints:
            raise ConfigError("scripted expert: no waypoints")
        self.sim = sim
        self.ik = IKSolver(sim.model)
        self.dt = 1.0 / control_hz
        self.waypoints = list(waypoints)
        # Joint targets move at most this much per tick (rad): the first ticks re-orient the wrist from home, and a
        # bridge's per-tick step limit never has to clip the expert.
        self.max_step = max_joint_speed / control_hz
        q = sim.joint_positions()
        self.q_cmd = q.copy()
        start, _ = self.ik.forward(q)
        self._segments = self._plan(start)
        self.tick = 0
        self.max_ik_error = 0.0

    def _plan(self, start: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float, float, int, int]]:
        """Per waypoint: (from, to, yaw, grip, move ticks, hold ticks)."""
        segs, prev = [], np.asarray(start, float)
        for w in self.waypoints:
            to = np.asarray(w.pos, float)
            n_move = max(1, math.ceil(np.linalg.norm(to - prev) / (w.speed * self.dt)))
            segs.append((prev, to, w.yaw, w.grip, n_move, max(0, round(w.hold / self.dt))))
            prev = to
        return segs

    @property
    def total_ticks(self) -> int:
        return sum(s[4] + s[5] for s in self._segments)

    @property
    def done(self) -> bool:
        return self.tick >= self.total_ticks

    def _desired(self, tick: int) -> tuple[np.ndarray, float, float]:
        t = tick
        for a, b, yaw, grip, n_move, n_hold in self._segments:
            if t < n_move + n_hold:
                s = min(1.0, (t + 1) / n_move)
                s = 0.5 - 0.5 * math.cos(math.pi * s)  # smooth start and stop of each segment
                return a + s * (b - a), yaw, grip
            t -= n_move + n_hold
        a, b, yaw, grip, _, _ = self._segments[-1]
        return b, yaw, grip

    def act(self) -> np.ndarray:
        """The joint target for this control tick (hold the last one once the script is done)."""
        pos, yaw, grip = self._desired(self.tick)
        q, err = self.ik.solve(pos, top_down_rotation(yaw), self.q_cmd)
        self.max_ik_error = max(self.max_ik_error, err)
        q[5] = grip
        q = self.q_cmd + np.clip(q - self.q_cmd, -self.max_step, self.max_step)
        self.q_cmd = q
        self.tick += 1
        return q.copy()


# ---------------------------------------------------------------- per-task scripts
READY = (0.0, 0.10, 0.10)  # above the middle of the workspace, tool down: where every script starts
LIFT_Z = 0.07  # transport height: jaw tips clear the bin's 4 cm rim, a held cube clears the 3 cm block


def _ready(yaw: float, grip: float) -> Waypoint:
    return Waypoint(READY, yaw, grip, speed=0.15, hold=0.2)


def _plan_touch(sim: KochSim) -> list[Waypoint]:
    cube, q = sim.object_pose("cube")
    yaw = jaw_yaw_for(yaw_of(q), arm_azimuth(cube))
    # Closed jaws come down onto the cube's top face: contact without pushing it through the table.
    touch_z = cube[2] + CUBE_HALF + JAW_BELOW_TOOL - 0.004
    return [
        _ready(yaw, GRIPPER_CLOSED),
        Waypoint((cube[0], cube[1], LIFT_Z), yaw, GRIPPER_CLOSED, speed=0.15, hold=0.1),
        Waypoint((cube[0], cube[1], touch_z), yaw, GRIPPER_CLOSED, speed=0.06, hold=0.5),
    ]


def _plan_stack(sim: KochSim) -> list[Waypoint]:
    cube, cq = sim.object_pose("cube")
    block, bq = sim.object_pose("block")
    yaw = jaw_yaw_for(yaw_of(cq), arm_azimuth(cube))
    place_yaw = jaw_yaw_for(yaw_of(bq), arm_azimuth(block))
    grasp = grasp_z_for(cube[2])
    # Release with the cube's bottom 5 mm above the block top (the cube's centre sits at the tool point).
    release_z = block[2] + BLOCK_HALF[2] + CUBE_HALF + 0.005 + (grasp - cube[2])
    return [
        _ready(yaw, GRIPPER_OPEN),
        *pick_place_waypoints(cube, yaw, grasp, block, release_z, place_yaw, LIFT_Z),
    ]


def _plan_place(sim: KochSim) -> list[Waypoint]:
    eraser, eq = sim.object_pose("eraser")
    bin_pos, _ = sim.object_pose("bin")
    # Grip across the eraser's narrow side: the jaws close along its local y axis.
    yaw = jaw_yaw_for(yaw_of(eq) + math.pi / 2, arm_azimuth(eraser), symmetry=2)
    grasp = grasp_z_for(eraser[2])
    release_z = BIN_HEIGHT + JAW_BELOW_TOOL + 0.012  # jaw tips above the rim, the eraser drops in
    place_yaw = jaw_yaw_for(yaw, arm_azimuth(bin_pos), symmetry=2)
    return [
        _ready(yaw, GRIPPER_OPEN),
        *pick_place_waypoints(eraser, yaw, grasp, bin_pos, release_z, place_yaw, LIFT_Z),
    ]


EXPERT_PLANS: dict[str, Callable[[KochSim], list[Waypoint]]] = {
    "touch_cube": _plan_touch,
    "stack_cube": _plan_stack,
    "place_in_bin": _plan_place,
}


def make_expert(sim: KochSim, control_hz: float = CONTROL_HZ) -> ScriptedExpert:
    """The scripted expert for the sim's current task and object layout (call right after ``sim.reset``)."""
    try:
        plan = EXPERT_PLANS[sim.task_name]
    except KeyError:
        raise ConfigError(
            f"no scripted expert for task {sim.task_name!r}; expected one of {sorted(EXPERT_PLANS)}"
        ) from None
    return ScriptedExpert(sim, plan(sim), control_hz)
