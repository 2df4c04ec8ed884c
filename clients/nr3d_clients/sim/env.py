"""KochSim: the MuJoCo Koch-style arm driven by a torque source, its cameras, and a real-time runner.

The physics never computes a control law itself. Every 2 ms substep it asks a *torque source* for the joint
torques (``torques(q, qd)``) and reports the result back (``update_measurement(q, qd, tau)``): either the plain
``PDTorqueSource`` below (the MIT law with targets set in Python, for physics tests) or the CAN engineer's
``SimMotorBank`` (the simulated motor firmware answering MIT frames on a python-can bus).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from nr3d_clients.sim.arm_model import (
    DEFAULT_CAMERAS,
    HOME_Q,
    JOINT_NAMES,
    TOOL_SITE,
    TORQUE_LIMITS,
    ArmSceneConfig,
    CameraConfig,
    load_model,
)
from nr3d_serve.errors import ConfigError, InputError
from nr3d_serve.spec import intrinsics_from_fov

MAX_IMAGE_SIZE = (960, 1280)  # the model's offscreen framebuffer (offheight, offwidth)


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    """(H, W) as ints within 8..960 x 8..1280 (what the offscreen framebuffer holds), else ConfigError."""
    try:
        h, w = size
    except (TypeError, ValueError):
        raise ConfigError(f"image size must be (height, width), got {size!r}") from None
    ok = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (h, w))
    if not (ok and 8 <= h <= MAX_IMAGE_SIZE[0] and 8 <= w <= MAX_IMAGE_SIZE[1]):
        raise ConfigError(
            f"image size must be HxW integers within 8..{MAX_IMAGE_SIZE[0]} x 8..{MAX_IMAGE_SIZE[1]},"
            f" got {size!r}"
        )
    return int(h), int(w)


@runtime_checkable
class TorqueSource(Protocol):
    """What the physics calls every substep (the motor firmware's side of the current loop)."""

    def torques(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray: ...

    def update_measurement(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None: ...


# Default PD gains (kp N·m/rad, kd N·m·s/rad) of the Python torque source, per joint: stiff enough that gravity
# sag stays ~1 cm at the tool with the realistic torque limits.
PD_KP = (8.0, 10.0, 8.0, 5.0, 3.0, 3.0)
PD_KD = (0.3, 0.3, 0.2, 0.12, 0.08, 0.08)


class PDTorqueSource:
    """The MIT law tau = kp (q* - q) + kd (0 - qd), clamped to the torque limits, with targets set from Python."""

    def __init__(
        self,
        kp: Sequence[float] = PD_KP,
        kd: Sequence[float] = PD_KD,
        torque_limits: Sequence[float] | None = None,
    ) -> None:
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        lim = [TORQUE_LIMITS[n] for n in JOINT_NAMES] if torque_limits is None else torque_limits
        self.torque_limits = np.asarray(lim, dtype=float)
        for label, arr in (("kp", self.kp), ("kd", self.kd), ("torque_limits", self.torque_limits)):
            if arr.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise ConfigError(
                    f"PD torque source: {label} must be {len(JOINT_NAMES)} finite values >= 0, got {arr}"
                )
        self.target: np.ndarray | None = None  # None: hold wherever the arm is on the first call
        self.q = np.zeros(len(JOINT_NAMES))
        self.qd = np.zeros(len(JOINT_NAMES))
        self.tau = np.zeros(len(JOINT_NAMES))
        self._lock = threading.Lock()

    def set_target(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)):
            raise InputError(f"joint target must be {len(JOINT_NAMES)} finite values, got {q}")
        with self._lock:
            self.target = q.copy()

    def torques(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        with self._lock:
            if self.target is None:
                self.target = np.array(q, dtype=float)
            tau = self.kp * (self.target - q) - self.kd * qd
        return np.clip(tau, -self.torque_limits, self.torque_limits)

    def update_measurement(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        self.q, self.qd, self.tau = q.copy(), qd.copy(), tau.copy()


class KochSim:
    """The simulated arm: ``reset(task, seed)``, ``step(dt)``, cameras, joint state and privileged object poses.

    Every method that reads or writes the MuJoCo state takes ``self.lock`` (re-entrant), so a ``RealtimeRunner``
    stepping in its thread and a client rendering in another never interleave.
    """

    def __init__(
        self,
        task: str = "touch_cube",
        *,
        cameras: Sequence[CameraConfig] = DEFAULT_CAMERAS,
        image_size: tuple[int, int] = (96, 128),
        fovy_deg: float | None = None,
        torque_source: TorqueSource | None = None,
        seed: int = 0,
        shadows: bool = False,
    ) -> None:
        h, w = _check_size(image_size)
        if fovy_deg is not None:
            if not (0.0 < fovy_deg < 180.0):
                raise ConfigError(f"field of view must be in (0, 180) degrees, got {fovy_deg}")
            cameras = [CameraConfig(c.name, c.pos, c.target, float(fovy_deg), c.up) for c in cameras]
        self.cameras: tuple[CameraConfig, ...] = tuple(cameras)
        self.image_size = (h, w)
        self.shadows = bool(shadows)
        self.torque_source: TorqueSource = torque_source if torque_source is not None else PDTorqueSource()
        self.lock = threading.RLock()
        self._models: dict[tuple[str, ...], mujoco.MjModel] = {}
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.task_name = ""
        self.task_info: dict = {}
        self.reset(task, seed)

    # ---------------------------------------------------------------- episode
    def reset(self, task: str | None = None, seed: int = 0) -> dict:
        """Load the task's scene, put the arm at home and the objects where the seeded task sampler puts them."""
        from nr3d_clients.sim.tasks import get_task  # tasks import this module

        t = get_task(task or self.task_name)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"reset: the layout seed must be an integer >= 0, got {seed!r}")
        with self.lock:
            if t.objects not in self._models:
                self._models[t.objects] = load_model(
                    ArmSceneConfig(objects=t.objects, cameras=self.cameras, shadows=self.shadows)
                )
            model = self._models[t.objects]
            if model is not self.model:
                self._close_renderers()
                self.model = model
                t_prev = 0.0 if self.data is None else float(self.data.time)
                self.data = mujoco.MjData(model)
                self.data.time = t_prev
                self._qadr = np.array([model.joint(n).qposadr[0] for n in JOINT_NAMES])
                self._vadr = np.array([model.joint(n).dofadr[0] for n in JOINT_NAMES])
                self._act = np.array([model.actuator(n).id for n in JOINT_NAMES])
            # Sim time keeps running across resets: the motor firmware and a bridge clocked by it never see time
            # go backwards (their timeouts and target stamps compare against it).
            t_prev = float(self.data.time)
            mujoco.mj_resetData(self.model, self.data)
            self.data.time = t_prev
            self.episode_start_s = t_prev
            self._goal_time = t_prev
            self.data.qpos[self._qadr] = HOME_Q
            self.task_name = t.name
            self.task_info = t.place_objects(self, np.random.default_rng(seed))
            mujoco.mj_forward(self.model, self.data)
            if isinstance(self.torque_source, PDTorqueSource):
                self.torque_source.target = None
            self._report_teleport()
            return dict(self.task_info)

    def _report_teleport(self) -> None:
        # The encoders see a teleported arm at once: without this the motor firmware would report (and a bridge
        # starting now would hold) the pose from before the reset.
        q, qd = self.data.qpos[self._qadr].copy(), self.data.qvel[self._vadr].copy()
        self.torque_source.update_measurement(q, qd, np.zeros_like(q))

    def step(self, dt: float) -> None:
        """Advance physics by ``dt`` seconds in substeps of the model timestep, asking the torque source each one.

        Substeps are counted against an accumulated goal time, so 1/30 s ticks take 17, 17, 16, ... substeps of
        2 ms and sim time stays exactly on the 30 Hz grid instead of drifting 2 % ahead.
        """
        if not (math.isfinite(dt) and dt >= 0):
            raise InputError(f"step: dt must be a finite number of seconds >= 0, got {dt!r}")
        with self.lock:
            m, d = self.model, self.data
            self._goal_time = max(self._goal_time, float(d.time) - m.opt.timestep / 2) + dt
            n = max(0, round((self._goal_time - float(d.time)) / m.opt.timestep))
            for _ in range(n):
                q, qd = d.qpos[self._qadr].copy(), d.qvel[self._vadr].copy()
                tau = np.asarray(self.torque_source.torques(q, qd), dtype=float)
                if tau.shape != q.shape or not np.all(np.isfinite(tau)):
                    # A garbage torque never reaches the joints: the motors go limp instead.
                    raise InputError(f"torque source returned {tau!r}; expected {len(q)} finite torques")
                d.ctrl[self._act] = tau
                mujoco.mj_step(m, d)
                applied = np.clip(tau, m.actuator_ctrlrange[self._act, 0], m.actuator_ctrlrange[self._act, 1])
                self.torque_source.update_measurement(
                    d.qpos[self._qadr].copy(), d.qvel[self._vadr].copy(), applied
                )

    def clock(self) -> float:
        """Simulated time (s), monotonic across resets: the motor firmware's (and a lockstep bridge's) clock."""
        return float(self.data.time)

    def episode_time(self) -> float:
        """Simulated seconds since the last reset."""
        return float(self.data.time) - self.episode_start_s

    # ---------------------------------------------------------------- state
    def joint_positions(self) -> np.ndarray:
        with self.lock:
            return self.data.qpos[self._qadr].copy()

    def joint_velocities(self) -> np.ndarray:
        with self.lock:
            return self.data.qvel[self._vadr].copy()

    def set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport the arm (tests, IK scratch); velocities are zeroed."""
        q = np.asarray(q, dtype=float)
        if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)):
            # MuJoCo's collision code crashes the process (SIGSEGV) on a non-finite pose: refuse it here.
            raise InputError(
                f"set_joint_positions: expected {len(JOINT_NAMES)} finite joint angles (rad), got {q}"
            )
        with self.lock:
            self.data.qpos[self._qadr] = q
            self.data.qvel[self._vadr] = 0.0
            mujoco.mj_forward(self.model, self.data)
            self._report_teleport()

    def tool_position(self) -> np.ndarray:
        with self.lock:
            return self.data.site(TOOL_SITE).xpos.copy()

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and quaternion (w, x, y, z) of a scene object's body."""
        with self.lock:
            try:
                b = self.data.body(name)
            except KeyError as e:
                raise InputError(f"no object {name!r} in the {self.task_name!r} scene") from e
            return b.xpos.copy(), b.xquat.copy()

    def in_contact(self, geoms_a: Sequence[str], geoms_b: Sequence[str]) -> bool:
        """Whether any geom of the first group touches any geom of the second (bodies' geoms by body name too)."""
        with self.lock:
            a, b = self._geom_ids(geoms_a), self._geom_ids(geoms_b)
            for c in self.data.contact[: self.data.ncon]:
                g1, g2 = int(c.geom1), int(c.geom2)
                if (g1 in a and g2 in b) or (g1 in b and g2 in a):
                    return True
            return False

    def _geom_ids(self, names: Sequence[str]) -> set[int]:
        ids: set[int] = set()
        for n in names:
            gid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n)
            if gid >= 0:
                ids.add(gid)
                continue
            bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, n)
            if bid < 0:
                raise InputError(f"no geom or body {n!r} in the {self.task_name!r} scene")
            ids.update(np.flatnonzero(self.model.geom_bodyid == bid).tolist())
        return ids

    # ---------------------------------------------------------------- cameras
    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def _camera(self, name: str) -> CameraConfig:
        for c in self.cameras:
            if c.name == name:
                return c
        raise InputError(f"unknown camera {name!r}; this sim has {self.camera_names}")

    def _size(self, height: int | None, width: int | None) -> tuple[int, int]:
        """An explicit render size (None: the sim's ``image_size``), checked like the constructor's."""
        h = self.image_size[0] if height is None else height
        w = self.image_size[1] if width is None else width
        return _check_size((h, w))

    def intrinsics(self, cam: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """Exact pinhole matrix of a MuJoCo camera: f = H / (2 tan(fovy / 2)), principal point at the centre."""
        h, w = self._size(height, width)
        return intrinsics_from_fov(h, w, self._camera(cam).fovy_deg)

    def _renderer(self, height: int, width: int) -> mujoco.Renderer:
        key = (height, width)
        if key not in self._renderers:
            try:
                self._renderers[key] = mujoco.Renderer(self.model, height=height, width=width)
            except mujoco.FatalError as e:
                raise ConfigError(
                    f"MuJoCo cannot create an OpenGL context ({e}); MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}."
                    " Headless: set MUJOCO_GL=egl (or osmesa) before mujoco is first imported"
                ) from e
        return self._renderers[key]

    def render(self, cam: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """RGB uint8 (H, W, 3), row 0 at the top of the image (mujoco.Renderer flips the GL buffer)."""
        self._camera(cam)
        h, w = self._size(height, width)
        with self.lock:
            r = self._renderer(h, w)
            r.disable_depth_rendering()
            r.update_scene(self.data, camera=cam)
            return r.render()

    def render_depth(self, cam: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """Depth float32 (H, W) in metres along the optical axis (z-depth, not ray length)."""
        self._camera(cam)
        h, w = self._size(height, width)
        with self.lock:
            r = self._renderer(h, w)
            r.enable_depth_rendering()
            try:
                r.update_scene(self.data, camera=cam)
                return np.asarray(r.render(), dtype=np.float32)
            finally:
                r.disable_depth_rendering()

    def camera_pose(self, cam: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation (columns: image right, image up, backwards) of a camera."""
        self._camera(cam)
        with self.lock:
            c = self.data.camera(cam)
            return c.xpos.copy(), c.xmat.reshape(3, 3).copy()

    def _close_renderers(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def close(self) -> None:
        with self.lock:
            self._close_renderers()


class RealtimeRunner:
    """Steps a KochSim in a background thread, locked to wall-clock time (sim time = wall time since start).

    For closed loops with a remote policy: the motor firmware reads ``sim.clock()``; renders and state reads take
    ``sim.lock`` (``runner.lock``), so they see a consistent state between physics chunks.
    """

    def __init__(self, sim: KochSim, chunk_s: float = 0.004, rate: float = 1.0) -> None:
        if not (math.isfinite(chunk_s) and chunk_s > 0) or not (math.isfinite(rate) and rate > 0):
            raise ConfigError(
                f"RealtimeRunner: chunk_s and rate must be finite and positive, got {chunk_s}, {rate}"
            )
        self.sim = sim
        self.lock = sim.lock
        self.chunk_s = chunk_s
        self.rate = rate
        self.max_lag_s = 0.0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> RealtimeRunner:
        if self._thread is not None:
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="koch-sim-realtime", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        t0_wall, t0_sim = time.monotonic(), self.sim.clock()
        dt = self.sim.model.opt.timestep
        try:
            while not self._stop.is_set():
                target = t0_sim + (time.monotonic() - t0_wall) * self.rate
                behind = target - self.sim.clock()
                if behind > dt / 2:
                    self.max_lag_s = max(self.max_lag_s, behind)
                    self.sim.step(
                        min(behind, 0.05)
                    )  # catch up in bounded chunks so the lock is released often
                else:
                    time.sleep(self.chunk_s)
        except BaseException as e:  # reported to whoever stops the runner
            self.error = e

    def stop(self) -> None:
        """Stop stepping; re-raises a physics error that happened in the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.error is not None:
            err, self.error = self.error, None
            raise err

    def __enter__(self) -> RealtimeRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
