"""Record scripted-expert demonstrations as a LeRobot v3 dataset, driving the arm through the CAN path.

Per 30 Hz control tick, in lockstep with the physics (so recording runs faster than real time):

    render cameras, read the measured joints  ->  expert.act() -> joint target
    -> Bridge.set_target / Bridge.tick(sim.clock())  -> MIT frames on a python-can virtual bus
    -> SimMotorBank (simulated firmware) -> torques every 2 ms substep of sim.step(1/30)

The frame stores what a real robot would log: both camera images, ``observation.state`` = the joint positions the
motors reported over CAN, ``action`` = the joint target sent to the bridge, the task instruction. Only successful
episodes are kept; failures are counted and reported. ``depth=True`` also stores each camera's ground-truth depth
in metres (float16, ``depth/observation.images.<cam>/chunk-000/file-000.npy``, one (H, W) map per frame) for
pretraining the depth network on RGB-D pairs.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nr3d_clients.sim.arm_model import JOINT_NAMES
from nr3d_clients.sim.env import KochSim, PDTorqueSource
from nr3d_clients.sim.expert import CONTROL_HZ, make_expert
from nr3d_clients.sim.tasks import episode_seed, get_task
from nr3d_serve.errors import ConfigError, MotorError

DRIVES = ("can", "pd")
SETTLE_S = 0.4  # after the script ends, let objects come to rest before judging success
_CHANNELS = itertools.count()


@dataclass(frozen=True)
class RecordConfig:
    """What ``nr3d-sim record`` records; ``episodes`` successful demonstrations, at most ``max_attempts`` tries."""

    task: str
    episodes: int
    out: Path
    seed: int = 0
    image_size: tuple[int, int] = (96, 128)
    fovy_deg: float | None = None
    cameras: tuple[str, ...] = ("front", "top")
    depth: bool = False
    video: bool = True
    drive: str = "can"
    max_attempts: int | None = None  # None: 2 * episodes + 5
    overwrite: bool = False
    split: str = "train"

    def __post_init__(self) -> None:
        get_task(self.task)
        if not (isinstance(self.episodes, int) and self.episodes > 0):
            raise ConfigError(f"episodes must be a positive integer, got {self.episodes!r}")
        if self.drive not in DRIVES:
            raise ConfigError(f"drive must be one of {DRIVES}, got {self.drive!r}")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"cameras must be unique and non-empty, got {self.cameras!r}")
        if self.max_attempts is not None and self.max_attempts < self.episodes:
            raise ConfigError(f"max_attempts={self.max_attempts} is below episodes={self.episodes}")
        # Validates the split name and that every seed an attempt may use stays inside its split's range.
        episode_seed(self.split, 0, self.seed)
        episode_seed(self.split, self.attempt_limit - 1, self.seed)

    @property
    def attempt_limit(self) -> int:
        """How many seeds ``record`` tries at most: ``max_attempts``, or 2 * episodes + 5."""
        return self.max_attempts if self.max_attempts is not None else 2 * self.episodes + 5


@dataclass
class RecordResult:
    out: Path
    saved: int
    attempts: int
    failed_seeds: list[int] = field(default_factory=list)
    errors: dict[int, str] = field(default_factory=dict)  # seed -> why the bridge stopped the arm
    frames: int = 0
    wall_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "saved": self.saved,
            "attempts": self.attempts,
            "failed": len(self.failed_seeds),
            "failed_seeds": self.failed_seeds,
            "motor_errors": {str(k): v for k, v in self.errors.items()},
            "frames": self.frames,
            "wall_s": round(self.wall_s, 2),
        }


class CanDrive:
    """Bridge -> python-can virtual bus -> SimMotorBank -> physics, all clocked by sim time (lockstep)."""

    def __init__(self, sim: KochSim) -> None:
        import can

        from nr3d_clients.arm_config import koch_bridge_config, koch_sim_motor_configs
        from nr3d_clients.bridge import Bridge
        from nr3d_clients.sim.can_motors import SimMotorBank

        channel = f"nr3d-record-{os.getpid()}-{next(_CHANNELS)}"
        self._buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
        bank: SimMotorBank | None = None
        try:
            bank = self.bank = SimMotorBank(self._buses[0], koch_sim_motor_configs(), clock=sim.clock)
            sim.torque_source = bank
            bank.start()
            # Lockstep: physics waits for the bridge, so waiting longer for replies costs nothing when they come
            # at once and keeps a busy machine's scheduling delays from counting as silent motors. The motors'
            # CAN timeout runs on sim time, which stands still during those waits: it only has to exceed the
            # wall-time bound the config checks (two periods plus the reply timeout), and never trips here.
            cfg = koch_bridge_config(
                interface="virtual",
                channel=channel,
                reply_timeout_s=0.25,
                start_timeout_s=1.0,
                can_timeout_s=0.5,
            )
            self.bridge = Bridge(self._buses[1], cfg, clock=sim.clock)
        except BaseException:  # nothing half-built stays behind: the motor thread stops, the buses close
            if bank is not None:
                bank.stop()
            for b in self._buses:
                b.shutdown()
            raise
        self.sim = sim

    def begin(self) -> None:
        # Runs the bridge's start sequence at the freshly reset pose: every motor answers, hold, enable.
        self.bridge.reset()

    def measured(self) -> np.ndarray:
        return np.asarray(self.bridge.state.positions, dtype=np.float64)

    def command(self, q: np.ndarray) -> None:
        now = self.sim.clock()
        self.bridge.set_target(q, stamp_s=now)
        self.bridge.tick(now)

    def close(self) -> None:
        try:
            self.bridge.close()
        finally:
            self.bank.stop()
            for b in self._buses:
                b.shutdown()


class PDDrive:
    """The plain PD torque source (no CAN): for physics tests and comparisons."""

    def __init__(self, sim: KochSim) -> None:
        self.source = PDTorqueSource()
        sim.torque_source = self.source
        self.sim = sim

    def begin(self) -> None:
        self.source.target = None

    def measured(self) -> np.ndarray:
        return self.sim.joint_positions()

    def command(self, q: np.ndarray) -> None:
        self.source.set_target(q)

    def close(self) -> None:
        pass


def run_expert_episode(
    sim: KochSim,
    drive: CanDrive | PDDrive,
    frame_cb: Callable[[np.ndarray, np.ndarray], object] | None = None,
) -> bool:
    """One scripted episode from the current reset state; ``frame_cb(state, action)`` is called every tick
    before the physics advances. Returns whether the task succeeded."""
    task = get_task(sim.task_name)
    drive.begin()
    expert = make_expert(sim)
    dt = 1.0 / CONTROL_HZ
    end = min(task.max_ticks(), expert.total_ticks + math.ceil(SETTLE_S * CONTROL_HZ))
    for _ in range(end):
        state = drive.measured()
        action = expert.act()
        if frame_cb is not None:
            frame_cb(state, action)
        drive.command(action)
        sim.step(dt)
    return task.success(sim)


def record(cfg: RecordConfig, progress: bool = True) -> RecordResult:
    """Record ``cfg.episodes`` successful expert demonstrations into a new LeRobot v3 dataset at ``cfg.out``."""
    import time

    from nr3d_export.data.lerobot import LeRobotWriter
    from tqdm import tqdm

    t0 = time.perf_counter()
    task = get_task(cfg.task)
    sim = KochSim(
        cfg.task, image_size=cfg.image_size, fovy_deg=cfg.fovy_deg, seed=episode_seed(cfg.split, 0, cfg.seed)
    )
    unknown = [c for c in cfg.cameras if c not in sim.camera_names]
    if unknown:
        sim.close()
        raise ConfigError(f"unknown cameras {unknown}; the sim has {list(sim.camera_names)}")
    h, w = cfg.image_size
    result = RecordResult(Path(cfg.out), 0, 0)
    max_attempts = cfg.attempt_limit
    drive: CanDrive | PDDrive | None = None
    try:
        drive = CanDrive(sim) if cfg.drive == "can" else PDDrive(sim)
        try:
            writer = LeRobotWriter(
                cfg.out,
                fps=CONTROL_HZ,
                robot_type="koch_sim",
                cameras=cfg.cameras,
                image_size=(h, w),
                state_names=JOINT_NAMES,
                action_names=JOINT_NAMES,
                intrinsics={c: sim.intrinsics(c) for c in cfg.cameras},
                video=cfg.video,
                depth_cameras=cfg.cameras if cfg.depth else (),
                action_kinds=("continuous",) * len(JOINT_NAMES),
                overwrite=cfg.overwrite,
            )
        except OSError as e:  # e.g. --out below a regular file, or in a directory that cannot be written
            blocker = next((a for a in Path(cfg.out).parents if a.exists() and not a.is_dir()), None)
            why = f"{str(blocker)!r} is a file, not a directory" if blocker is not None else str(e)
            raise ConfigError(
                f"cannot create the dataset at --out {str(cfg.out)!r}: {why}; expected a path in a writable"
                " directory"
            ) from e
        with writer:
            ep_frames = [0]

            def on_frame(state: np.ndarray, action: np.ndarray) -> None:
                ep_frames[0] += 1
                images = {c: sim.render(c) for c in cfg.cameras}
                depth = {c: sim.render_depth(c) for c in cfg.cameras} if cfg.depth else None
                writer.add_frame(images, state, action, task.instruction, depth=depth)

            bar = tqdm(total=cfg.episodes, desc=f"record {cfg.task}", unit="ep", disable=not progress)
            for attempt in range(max_attempts):
                if result.saved >= cfg.episodes:
                    break
                seed = episode_seed(cfg.split, attempt, cfg.seed)
                sim.reset(cfg.task, seed)
                result.attempts += 1
                ep_frames[0] = 0
                try:
                    ok = run_expert_episode(sim, drive, on_frame)
                except MotorError as e:  # the bridge stopped the arm: a failed demonstration, reported
                    ok = False
                    result.errors[seed] = str(e)
                if ok:
                    writer.save_episode()
                    result.saved += 1
                    result.frames += ep_frames[0]
                    bar.update(1)
                else:
                    writer.discard_episode()
                    result.failed_seeds.append(seed)
                bar.set_postfix(failed=len(result.failed_seeds))
            bar.close()
            if result.saved == 0:
                raise ConfigError(
                    f"no successful {cfg.task} episodes in {result.attempts} attempts; nothing was written"
                )
    finally:
        try:
            if drive is not None:
                drive.close()
        finally:
            sim.close()
    result.wall_s = time.perf_counter() - t0
    return result


def expert_successes(
    task: str, seeds: Sequence[int], drive: str = "pd", image_size: tuple[int, int] = (64, 80)
) -> list[bool]:
    """Run the expert (no recording) on ``seeds``; the success of each (for benches and tests)."""
    sim = KochSim(task, image_size=image_size)
    d: CanDrive | PDDrive = CanDrive(sim) if drive == "can" else PDDrive(sim)
    try:
        out = []
        for s in seeds:
            sim.reset(task, s)
            out.append(run_expert_episode(sim, d))
        return out
    finally:
        d.close()
        sim.close()
