"""The three tasks of the paper's real-world study, in simulation: touch_cube, stack_cube, place_in_bin.

Each task names its scene objects, samples their poses from a seeded numpy Generator, checks success on the
privileged simulator state, and has a time limit (seconds; ``max_ticks`` converts at the 30 Hz control rate).

Workspace: objects are placed at radius r from the shoulder-pan axis and azimuth a (a = 90 deg is straight ahead,
world +y), r within 0.08-0.15 m and a within 40-140 deg: the region a top-down grasp reaches with the Koch's
0.11 m upper arm and 0.10 m forearm while lifting 7 cm above the table.

Train / eval split ("unseen positions"): every episode's poses come from ``np.random.default_rng(seed)``;
``episode_seed("train", i, base)`` = base + i and ``episode_seed("eval", i, base)`` = EVAL_SEED_OFFSET + base + i, with
base, i >= 0 and training seeds kept below EVAL_SEED_OFFSET (ConfigError otherwise), so the evaluation layouts were
never seen in training.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from nr3d_clients.sim.arm_model import (
    BIN_HEIGHT,
    BIN_INNER_HALF,
    BIN_WALL,
    BLOCK_HALF,
    CUBE_HALF,
    ERASER_HALF,
)
from nr3d_serve.errors import ConfigError

if TYPE_CHECKING:
    from nr3d_clients.sim.env import KochSim

CONTROL_HZ = 30.0
EVAL_SEED_OFFSET = 1_000_000
PAN_AXIS_XY = np.array([0.0, -0.012])  # the shoulder-pan axis in the world (the arm base is yawed to face +y)
R_RANGE = (0.08, 0.15)
AZ_RANGE = (math.radians(40.0), math.radians(140.0))
GRIPPER_BODIES = ("hand", "finger")
TOUCH_DIST = 0.02  # m, tool point to cube centre counts as a touch
STACK_Z_TOL = 0.006  # m, cube centre height above the block top vs one cube half-height
# A stack is a cube at rest on the block: one sliding or tumbling across the block's top (which then falls off)
# passes through the stacked pose, and closed-loop evaluation stops at the first tick the check holds.
REST_SPEED = 0.02  # m/s
REST_SPIN = 0.5  # rad/s


def episode_seed(split: str, index: int, base_seed: int = 0) -> int:
    """The seed of episode ``index``: training and evaluation draw from disjoint seed ranges.

    Training seeds are ``base_seed + index`` in [0, EVAL_SEED_OFFSET), evaluation seeds EVAL_SEED_OFFSET +
    ``base_seed + index``; a base seed or index that would leave its range (negative, or a training seed reaching
    the evaluation range) raises ConfigError instead of silently sharing layouts between the splits.
    """
    if split not in ("train", "eval"):
        raise ConfigError(f"split must be 'train' or 'eval', got {split!r}")
    for label, v in (("base seed", base_seed), ("episode index", index)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ConfigError(f"{label} must be an integer >= 0, got {v!r}")
    seed = int(base_seed) + int(index)
    if split == "eval":
        return EVAL_SEED_OFFSET + seed
    if seed >= EVAL_SEED_OFFSET:
        raise ConfigError(
            f"training seed {seed} (base seed {base_seed} + episode {index}) would reach the evaluation split"
            f" (seeds >= {EVAL_SEED_OFFSET}); training base seed + attempts must stay below {EVAL_SEED_OFFSET}"
        )
    return seed


BASE_HALF = 0.045  # the arm's base plate is a 9 cm square at the world origin


def _clear_of_base(xy: np.ndarray, radius: float, margin: float = 0.006) -> bool:
    gap = np.maximum(np.abs(xy) - BASE_HALF, 0.0)
    return float(np.linalg.norm(gap)) > radius + margin


def workspace_xy(
    rng: np.random.Generator, radius: float = 0.0, r_range: tuple[float, float] = R_RANGE
) -> np.ndarray:
    """A reachable point (uniform in radius and azimuth about the pan axis) where an object of bounding-circle
    ``radius`` stays clear of the arm's base plate."""
    for _ in range(1000):
        r, a = rng.uniform(*r_range), rng.uniform(*AZ_RANGE)
        xy = PAN_AXIS_XY + r * np.array([math.cos(a), math.sin(a)])
        if _clear_of_base(xy, radius):
            return xy
    raise ConfigError(f"no workspace point keeps an object of radius {radius} m clear of the base")


def arm_azimuth(xy: np.ndarray) -> float:
    """Azimuth (rad) of a point seen from the pan axis."""
    d = np.asarray(xy[:2], float) - PAN_AXIS_XY
    return math.atan2(d[1], d[0])


def _place_free(sim: KochSim, name: str, pos: np.ndarray, yaw: float) -> None:
    adr = sim.model.joint(f"{name}_free").qposadr[0]
    sim.data.qpos[adr : adr + 3] = pos
    sim.data.qpos[adr + 3 : adr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def yaw_of(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _two_apart(
    rng: np.random.Generator,
    radii: tuple[float, float],
    min_dist: float,
    r_second: tuple[float, float] = R_RANGE,
) -> tuple[np.ndarray, np.ndarray]:
    for _ in range(1000):
        a, b = workspace_xy(rng, radii[0]), workspace_xy(rng, radii[1], r_second)
        if np.linalg.norm(a - b) >= min_dist:
            return a, b
    raise ConfigError(f"could not place two objects {min_dist} m apart in the workspace")


def _radius(half: tuple[float, ...]) -> float:
    """Bounding-circle radius of a box footprint."""
    return math.hypot(half[0], half[1])


CUBE_R = _radius((CUBE_HALF, CUBE_HALF))
BLOCK_R = _radius(BLOCK_HALF)
ERASER_R = _radius(ERASER_HALF)
BIN_R = _radius((BIN_INNER_HALF + BIN_WALL, BIN_INNER_HALF + BIN_WALL))
# The open moving jaw reaches ~4 cm beside a grasped object: keep the other object out of its sweep.
FINGER_SWEEP = 0.045


# ------------------------------------------------------------------ placement
def _place_touch(sim: KochSim, rng: np.random.Generator) -> dict:
    xy, yaw = workspace_xy(rng, CUBE_R), rng.uniform(-math.pi / 4, math.pi / 4)
    _place_free(sim, "cube", np.array([xy[0], xy[1], CUBE_HALF]), yaw)
    return {"cube_xy": xy.tolist(), "cube_yaw": yaw}


def _place_stack(sim: KochSim, rng: np.random.Generator) -> dict:
    cube, block = _two_apart(rng, (CUBE_R, BLOCK_R), CUBE_R + BLOCK_R + FINGER_SWEEP)
    cyaw, byaw = rng.uniform(-math.pi / 4, math.pi / 4), rng.uniform(-math.pi / 2, math.pi / 2)
    _place_free(sim, "cube", np.array([cube[0], cube[1], CUBE_HALF]), cyaw)
    _place_free(sim, "block", np.array([block[0], block[1], BLOCK_HALF[2]]), byaw)
    return {"cube_xy": cube.tolist(), "cube_yaw": cyaw, "block_xy": block.tolist(), "block_yaw": byaw}


def _place_bin(sim: KochSim, rng: np.random.Generator) -> dict:
    eraser, bin_xy = _two_apart(rng, (ERASER_R, BIN_R), ERASER_R + BIN_R + FINGER_SWEEP)
    eyaw = rng.uniform(-math.pi / 2, math.pi / 2)
    _place_free(sim, "eraser", np.array([eraser[0], eraser[1], ERASER_HALF[2]]), eyaw)
    # The bin is a static body: move it in the model (the scene model is private to this sim).
    sim.model.body_pos[sim.model.body("bin").id] = [bin_xy[0], bin_xy[1], 0.0]
    return {"eraser_xy": eraser.tolist(), "eraser_yaw": eyaw, "bin_xy": bin_xy.tolist()}


# ------------------------------------------------------------------ success
def _gripper_touches(sim: KochSim, obj: str) -> bool:
    return sim.in_contact(GRIPPER_BODIES, [obj])


def _touch_success(sim: KochSim) -> bool:
    cube, _ = sim.object_pose("cube")
    return _gripper_touches(sim, "cube") or float(np.linalg.norm(sim.tool_position() - cube)) < TOUCH_DIST


def _at_rest(sim: KochSim, name: str) -> bool:
    """Whether a free object is (nearly) still: its freejoint's linear (world) and angular (local) velocity."""
    adr = sim.model.joint(f"{name}_free").dofadr[0]
    v = sim.data.qvel[adr : adr + 6]
    return bool(np.linalg.norm(v[:3]) < REST_SPEED and np.linalg.norm(v[3:]) < REST_SPIN)


def _stack_success(sim: KochSim) -> bool:
    cube, _ = sim.object_pose("cube")
    block, bq = sim.object_pose("block")
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, bq)
    rot = rot.reshape(3, 3)
    local = rot.T @ (cube - block)  # cube centre in the block's frame
    # The block's top face is the one facing world up (a tipped-over block's local z is horizontal): the cube must
    # sit above that face, not beside the block on the table.
    up = int(np.argmax(np.abs(rot[2])))
    height = math.copysign(1.0, rot[2, up]) * local[up]
    on_top = abs(height - (BLOCK_HALF[up] + CUBE_HALF)) < STACK_Z_TOL
    inside = all(abs(local[i]) < BLOCK_HALF[i] for i in range(3) if i != up)
    return bool(on_top and inside and _at_rest(sim, "cube") and not _gripper_touches(sim, "cube"))


def _place_success(sim: KochSim) -> bool:
    eraser, _ = sim.object_pose("eraser")
    bin_pos, _ = sim.object_pose("bin")
    d = eraser - bin_pos
    inside = abs(d[0]) < BIN_INNER_HALF and abs(d[1]) < BIN_INNER_HALF
    below_rim = d[2] + ERASER_HALF[2] < BIN_HEIGHT
    return bool(inside and below_rim and not _gripper_touches(sim, "eraser"))


@dataclass(frozen=True)
class Task:
    """A task: its scene objects, the instruction stored in datasets, a seeded sampler, a success check."""

    name: str
    instruction: str
    objects: tuple[str, ...]
    time_limit_s: float
    place: Callable[[KochSim, np.random.Generator], dict]
    check: Callable[[KochSim], bool]

    def place_objects(self, sim: KochSim, rng: np.random.Generator) -> dict:
        return self.place(sim, rng)

    def success(self, sim: KochSim) -> bool:
        """Whether the episode succeeded, judged on one physics state: the check's several reads (poses,
        contacts) hold the sim's lock together, so a physics thread stepping the sim cannot step in between."""
        with sim.lock:
            return bool(self.check(sim))

    def max_ticks(self, control_hz: float = CONTROL_HZ) -> int:
        return math.ceil(self.time_limit_s * control_hz)


TASKS: dict[str, Task] = {
    "touch_cube": Task("touch_cube", "touch the red cube", ("cube",), 8.0, _place_touch, _touch_success),
    "stack_cube": Task(
        "stack_cube",
        "stack the red cube onto the blue block",
        ("cube", "block"),
        16.0,
        _place_stack,
        _stack_success,
    ),
    "place_in_bin": Task(
        "place_in_bin",
        "place the yellow eraser into the green bin",
        ("eraser", "bin"),
        16.0,
        _place_bin,
        _place_success,
    ),
}


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown task {name!r}; expected one of {sorted(TASKS)}") from None


__all__ = [
    "EVAL_SEED_OFFSET",
    "TASKS",
    "Task",
    "arm_azimuth",
    "episode_seed",
    "get_task",
    "workspace_xy",
    "yaw_of",
]
