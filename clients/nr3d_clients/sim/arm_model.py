"""The project's own MJCF of a Koch-style arm, built from primitive shapes (no copied model or mesh files).

Kinematics follow the published Koch v1.1 numbers (docs/sim.md): body offsets and joint
axes are given in the arm frame, in which the arm reaches along -x at home. The arm's base is yawed by -90 deg in
the world, so the arm faces world +y (the workspace lies at y > 0) with the table top at z = 0.

Actuators are plain torque motors (ctrlrange = +-torque limit): the motor firmware (``SimMotorBank``) or a PD torque
source computes the MIT law and the physics only applies the clamped torque, as a real servo's current loop would.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from nr3d_serve.errors import ConfigError
from nr3d_serve.spec import KOCH_JOINTS

JOINT_NAMES: tuple[str, ...] = KOCH_JOINTS
# Joint ranges (rad) from the published model.
JOINT_RANGES: dict[str, tuple[float, float]] = {
    "shoulder_pan": (-2.2, 2.2),
    "shoulder_lift": (-1.57, 0.6),
    "elbow_flex": (-1.57, 1.45),
    "wrist_flex": (-2.0, 2.0),
    "wrist_roll": (-3.14, 3.14),
    "gripper": (-1.6, 0.032),
}
# Realistic torque limits (N·m): XL430-W250 ~1.4 at 12 V, XL330-M288 ~0.52 at 5 V stall.
TORQUE_LIMITS: dict[str, float] = {
    "shoulder_pan": 1.4,
    "shoulder_lift": 1.4,
    "elbow_flex": 0.52,
    "wrist_flex": 0.52,
    "wrist_roll": 0.52,
    "gripper": 0.52,
}
# Reflected rotor inertia (kg·m²), viscous damping (N·m·s/rad) and friction loss (N·m) per joint. Scaled to the
# small servos, not Menagerie's (armature 0.5, friction 0.2 pair with its kp = 100 position actuators).
ARMATURE: dict[str, float] = {
    "shoulder_pan": 0.01,
    "shoulder_lift": 0.01,
    "elbow_flex": 0.006,
    "wrist_flex": 0.004,
    "wrist_roll": 0.003,
    "gripper": 0.003,
}
DAMPING: dict[str, float] = {n: 0.05 for n in JOINT_NAMES}
FRICTION_LOSS: dict[str, float] = {
    "shoulder_pan": 0.02,
    "shoulder_lift": 0.02,
    "elbow_flex": 0.015,
    "wrist_flex": 0.01,
    "wrist_roll": 0.01,
    "gripper": 0.01,
}
HOME_Q = np.zeros(6)  # all joints at 0: the published home pose
TOOL_SITE = "tool"
# In the hand frame: tool point between the jaws (gym-lowcostrobot's end-effector site).
TOOL_IN_HAND = np.array([-0.0643, 0.0033, 0.0011])
# The jaws reach this far past the tool point along the approach axis (m): grasps stay above the table by it.
JAW_BELOW_TOOL = 0.0117
# Gripper angles (rad): open wide enough for a 3 cm cube with margin; the closing target squeezes.
GRIPPER_OPEN = -1.0
GRIPPER_CLOSED = 0.0
_GRASP_ANGLE = -0.4  # moving jaw parallel to the static one at this angle (a 3 cm cube between them)

# Object half sizes (m) and masses (kg).
CUBE_HALF = 0.015
CUBE_MASS = 0.1
BLOCK_HALF = (0.04, 0.025, 0.015)
BLOCK_MASS = 0.3
ERASER_HALF = (0.025, 0.0125, 0.01)
ERASER_MASS = 0.03
BIN_INNER_HALF = 0.045
BIN_WALL = 0.005
BIN_HEIGHT = 0.04
OBJECT_NAMES: tuple[str, ...] = ("cube", "block", "eraser", "bin")


@dataclass(frozen=True)
class CameraConfig:
    """A fixed camera looking from ``pos`` at ``target`` (world frame, metres) with vertical field of view."""

    name: str
    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy_deg: float = 45.0
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if not (0.0 < self.fovy_deg < 180.0):
            raise ConfigError(f"camera {self.name!r}: fovy must be in (0, 180) degrees, got {self.fovy_deg}")
        if np.linalg.norm(np.subtract(self.target, self.pos)) < 1e-6:
            raise ConfigError(f"camera {self.name!r}: target {self.target} equals position {self.pos}")

    def xyaxes(self) -> np.ndarray:
        """MuJoCo's camera frame: x = image right, y = image up (the camera looks along its -z)."""
        f = np.subtract(self.target, self.pos).astype(float)
        f /= np.linalg.norm(f)
        up = np.asarray(self.up, float)
        right = np.cross(f, up)
        if np.linalg.norm(right) < 1e-6:
            raise ConfigError(
                f"camera {self.name!r}: up vector {self.up} is parallel to the viewing direction"
            )
        right /= np.linalg.norm(right)
        return np.concatenate([right, np.cross(right, f)])


# The dual-view setup of the paper: a front camera ~0.5 m in front of the arm looking back and down, and a top
# camera 0.6 m above the workspace looking straight down (image up = away from the robot); a side view as well.
DEFAULT_CAMERAS: tuple[CameraConfig, ...] = (
    CameraConfig("front", (0.0, 0.55, 0.32), (0.0, 0.13, 0.02)),
    CameraConfig("top", (0.0, 0.14, 0.60), (0.0, 0.14, 0.0), up=(0.0, 1.0, 0.0)),
    CameraConfig("side", (0.45, 0.14, 0.25), (0.0, 0.14, 0.03)),
)


@dataclass(frozen=True)
class ArmSceneConfig:
    """What varies between scenes: the task's objects, the cameras and the per-joint torque limits."""

    objects: tuple[str, ...] = ("cube",)
    cameras: tuple[CameraConfig, ...] = DEFAULT_CAMERAS
    torque_limits: dict[str, float] = field(default_factory=lambda: dict(TORQUE_LIMITS))
    timestep: float = 0.002
    # Shadow maps triple the CPU (llvmpipe) render time at small sizes (~8 -> ~25 ms per frame): off by default.
    shadows: bool = False

    def __post_init__(self) -> None:
        bad = [o for o in self.objects if o not in OBJECT_NAMES]
        if bad:
            raise ConfigError(f"unknown scene objects {bad}; expected any of {OBJECT_NAMES}")
        for name in JOINT_NAMES:
            t = self.torque_limits.get(name)
            if t is None or not (math.isfinite(t) and t > 0):
                raise ConfigError(f"torque limit for {name!r} must be finite and positive, got {t!r}")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names) or not names:
            raise ConfigError(f"camera names must be unique and non-empty, got {names}")


def _v(x: Sequence[float]) -> str:
    return " ".join(f"{float(a):.6g}" for a in x)


def _rz_quat(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _joint(name: str, axis: Sequence[float]) -> str:
    lo, hi = JOINT_RANGES[name]
    return (
        f'<joint name="{name}" axis="{_v(axis)}" range="{lo} {hi}" armature="{ARMATURE[name]}"'
        f' damping="{DAMPING[name]}" frictionloss="{FRICTION_LOSS[name]}"/>'
    )


def _moving_jaw_geoms() -> str:
    """The moving finger's jaw, placed in the finger frame so it is parallel to the static jaw at _GRASP_ANGLE."""
    pivot = np.array([-0.01315, -0.0075, 0.0145])
    # The gripper axis is (0, 0, -1): joint angle q rotates the finger by Rz(-q) in the hand frame, so a pose given
    # in the hand frame at q = _GRASP_ANGLE sits at Rz(_GRASP_ANGLE) (p - pivot) in the finger frame.
    r = _rz(_GRASP_ANGLE)
    jaw_hand = TOOL_IN_HAND + np.array([0.0064, -0.010 - 0.003, 0.0])
    bar_hand = np.array([-0.028, jaw_hand[1] - 0.001, TOOL_IN_HAND[2]])
    q = _v(_rz_quat(_GRASP_ANGLE))
    return (
        f'<geom name="jaw_moving" type="box" size="0.018 0.003 0.012" pos="{_v(r @ (jaw_hand - pivot))}"'
        f' quat="{q}" mass="0.015" friction="1.2 0.02 0.001" condim="4" rgba="0.85 0.85 0.85 1"/>'
        f'<geom name="finger_bar" type="box" size="0.014 0.004 0.008" pos="{_v(r @ (bar_hand - pivot))}"'
        f' quat="{q}" mass="0.005" rgba="0.2 0.2 0.2 1"/>'
    )


def _arm_xml() -> str:
    # Offsets and axes from the published chain (arm frame; no body rotations at home).
    tool_xy = "0 1 0 0 0 -1"  # site z = approach (hand -x), site x = from moving to static jaw (hand +y)
    return f"""
    <body name="base" pos="0 0 0" quat="0.7071068 0 0 -0.7071068">
      <geom name="base_plate" type="box" size="0.045 0.045 0.006" pos="0 0 0.006" rgba="0.2 0.2 0.2 1"/>
      <geom name="base_col" type="cylinder" size="0.025 0.0135" pos="0.012 0 0.0255" rgba="0.9 0.5 0.1 1"/>
      <body name="shoulder" pos="0.012 0 0.0409">
        {_joint("shoulder_pan", (0, 0, -1))}
        <geom type="box" size="0.02 0.03 0.01" pos="0 -0.01 0.008" mass="0.06" rgba="0.9 0.5 0.1 1"/>
        <body name="upper_arm" pos="0 -0.0209 0.0154">
          {_joint("shoulder_lift", (0, 1, 0))}
          <geom type="capsule" fromto="0 0 0 -0.0148 0.0065 0.1083" size="0.013" mass="0.064"
                rgba="0.95 0.95 0.95 1"/>
          <body name="forearm" pos="-0.0148 0.0065 0.1083">
            {_joint("elbow_flex", (0, -1, 0))}
            <geom type="capsule" fromto="0 0 0 -0.10048 0.00005 0.0027" size="0.011" mass="0.05"
                  rgba="0.9 0.5 0.1 1"/>
            <body name="wrist" pos="-0.10048 0.00005 0.0027">
              {_joint("wrist_flex", (0, 1, 0))}
              <geom type="capsule" fromto="0 0 0 -0.045 0.013097 0" size="0.01" mass="0.03"
                    rgba="0.95 0.95 0.95 1"/>
              <body name="hand" pos="-0.045 0.013097 0">
                {_joint("wrist_roll", (1, 0, 0))}
                <geom name="palm" type="box" size="0.0175 0.02 0.014" pos="-0.0225 0.01 0.0011" mass="0.03"
                      rgba="0.9 0.5 0.1 1"/>
                <geom name="jaw_static" type="box" size="0.018 0.003 0.012"
                      pos="{_v(TOOL_IN_HAND + np.array([0.0064, 0.023, 0.0]))}" mass="0.01" friction="1.2 0.02 0.001"
                      condim="4" rgba="0.85 0.85 0.85 1"/>
                <site name="{TOOL_SITE}" pos="{_v(TOOL_IN_HAND)}" xyaxes="{tool_xy}" size="0.004"
                      rgba="1 0 0 0.5" group="3"/>
                <body name="finger" pos="-0.01315 -0.0075 0.0145">
                  {_joint("gripper", (0, 0, -1))}
                  {_moving_jaw_geoms()}
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _object_xml(name: str) -> str:
    if name == "cube":
        h = CUBE_HALF
        return (
            f'<body name="cube" pos="0 0.15 {h}"><freejoint name="cube_free"/>'
            f'<geom name="cube" type="box" size="{h} {h} {h}" mass="{CUBE_MASS}" friction="0.5 0.01 0.001"'
            ' condim="4" rgba="0.85 0.1 0.1 1"/></body>'
        )
    if name == "block":
        return (
            f'<body name="block" pos="0.08 0.15 {BLOCK_HALF[2]}"><freejoint name="block_free"/>'
            f'<geom name="block" type="box" size="{_v(BLOCK_HALF)}" mass="{BLOCK_MASS}" friction="0.8 0.01 0.001"'
            ' condim="4" rgba="0.1 0.3 0.85 1"/></body>'
        )
    if name == "eraser":
        return (
            f'<body name="eraser" pos="-0.05 0.15 {ERASER_HALF[2]}"><freejoint name="eraser_free"/>'
            f'<geom name="eraser" type="box" size="{_v(ERASER_HALF)}" mass="{ERASER_MASS}"'
            ' friction="0.9 0.01 0.001" condim="4" rgba="0.95 0.85 0.2 1"/></body>'
        )
    # The bin is static: its body position is moved in the model at reset (no joint needed).
    a, w, hh = BIN_INNER_HALF, BIN_WALL, BIN_HEIGHT / 2
    rgba = 'rgba="0.2 0.6 0.3 1"'
    walls = [
        (f"0 0 {w / 2}", f"{a + w} {a + w} {w / 2}"),
        (f"{a + w / 2} 0 {hh}", f"{w / 2} {a + w} {hh}"),
        (f"{-a - w / 2} 0 {hh}", f"{w / 2} {a + w} {hh}"),
        (f"0 {a + w / 2} {hh}", f"{a} {w / 2} {hh}"),
        (f"0 {-a - w / 2} {hh}", f"{a} {w / 2} {hh}"),
    ]
    geoms = "".join(f'<geom type="box" pos="{p}" size="{s}" {rgba}/>' for p, s in walls)
    return f'<body name="bin" pos="0.08 0.15 0">{geoms}</body>'


def _room_xml() -> str:
    """Walls around the 3 m table, visual only: every camera ray ends on a surface within ~3 m, so ground-truth
    depth has no far-plane "sky" values (like a real room) and pseudo point clouds stay bounded."""
    c, half, h = 0.15, 1.5, 0.6  # table centre y, table half size, wall half height
    walls = [(f"0 {c - half} {h}", f"{half} 0.01 {h}"), (f"0 {c + half} {h}", f"{half} 0.01 {h}"),
             (f"{-half} {c} {h}", f"0.01 {half} {h}"), (f"{half} {c} {h}", f"0.01 {half} {h}")]  # fmt: skip
    return "".join(
        f'<geom type="box" pos="{p}" size="{sz}" material="wall" contype="0" conaffinity="0"/>'
        for p, sz in walls
    )


def build_mjcf(config: ArmSceneConfig | None = None) -> str:
    """The scene's MJCF text: table, arm, torque motors, the task's objects and the cameras."""
    cfg = config or ArmSceneConfig()
    cams = "".join(
        f'<camera name="{c.name}" pos="{_v(c.pos)}" xyaxes="{_v(c.xyaxes())}" fovy="{c.fovy_deg}"/>'
        for c in cfg.cameras
    )
    motors = "".join(
        f'<motor name="{n}" joint="{n}" gear="1" ctrllimited="true"'
        f' ctrlrange="{-cfg.torque_limits[n]} {cfg.torque_limits[n]}"/>'
        for n in JOINT_NAMES
    )
    objects = "".join(_object_xml(o) for o in cfg.objects)
    return f"""<mujoco model="nr3d_koch_sim">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual><global offwidth="1280" offheight="960"/><map znear="0.005" zfar="1.5"/>
    <quality shadowsize="{1024 if cfg.shadows else 0}"/></visual>
  <default><geom solref="0.005 1" solimp="0.95 0.99 0.001"/></default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3" width="256"
             height="256"/>
    <material name="table" texture="grid" texrepeat="24 24"/>
    <material name="wall" rgba="0.78 0.78 0.74 1"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.8 0.85" rgb2="0.35 0.38 0.42" width="64"
             height="64"/>
  </asset>
  <worldbody>
    <light pos="0.3 0.5 1.2" dir="-0.25 -0.4 -1" diffuse="0.7 0.7 0.7" castshadow="{str(cfg.shadows).lower()}"/>
    <light pos="-0.4 -0.2 1.0" dir="0.3 0.2 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="table" type="box" size="1.5 1.5 0.02" pos="0 0.15 -0.02" material="table" friction="0.6 0.01 0.001"/>
    {_room_xml()}
    {cams}
    {_arm_xml()}
    {objects}
  </worldbody>
  <contact><exclude body1="base" body2="shoulder"/><exclude body1="base" body2="upper_arm"/></contact>
  <actuator>{motors}</actuator>
</mujoco>"""


def load_model(config: ArmSceneConfig | None = None) -> mujoco.MjModel:
    """Compile the scene; a MuJoCo compile error becomes a ConfigError naming the cause."""
    try:
        return mujoco.MjModel.from_xml_string(build_mjcf(config))
    except ValueError as e:
        raise ConfigError(f"the simulated arm's MJCF did not compile: {e}") from e
