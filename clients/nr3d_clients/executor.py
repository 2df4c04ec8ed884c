"""The chunk executor: runs action chunks at the control rate while the next chunk is being computed.

A policy answers with a chunk of ``T`` actions; step ``i`` of a chunk is meant for the instant
``frame_stamp + i / fps`` (step 0 is the capture time of the frame it was computed from, the ONNX contract's
convention). The executor keeps a *plan*: for every future control tick, the predictions of every chunk that
covers it. Each tick it executes the merge of the predictions that are still fresh, and asks for the next chunk
(in a worker thread, so the ticker never waits for inference) when the fresh part of the plan runs short:

    remaining_ticks <= request_threshold * chunk_ticks          (LeRobot async inference, threshold 0.5)

Merging overlapping predictions for one tick (oldest chunk first, a_0 … a_n):
  - ``latest``:   a_n (the newest frame wins);
  - ``weighted``: a fold acc <- w_old * acc + (1 - w_old) * a_k (LeRobot's 0.3 old / 0.7 new blend);
  - ``ensemble``: ACT's temporal ensembling, sum_i w_i a_i / sum_i w_i with w_i = exp(-m * i), i = 0 the oldest.

Safety: a prediction whose source frame is older than ``max_frame_age_s`` at the tick it would run is never
executed, and when no fresh prediction is left the executor sends nothing (the bridge then holds the arm) or
calls the ``hold`` callable. Ticks without an action once running are counted as idle ticks.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from nr3d_serve.errors import ConfigError, Nr3dError
from nr3d_serve.spec import ActionChunk, Observation, Policy

log = logging.getLogger(__name__)

MergeMode = Literal["latest", "weighted", "ensemble"]
MERGE_MODES: tuple[str, ...] = ("latest", "weighted", "ensemble")
STATS_WINDOW = 100_000  # samples kept of each timing series (about 55 min at 30 Hz)
# a wall clock that disagrees with the monotonic tick schedule by more than this has been stepped (set by NTP or
# by hand): the plan's times are wall-clock, so the grid is re-anchored and the plan dropped
CLOCK_STEP_S = 0.1


@dataclass(frozen=True)
class ExecutorConfig:
    """How chunks are scheduled, merged and aged. Every value is validated at construction."""

    control_hz: float = 30.0
    request_threshold: float = 0.5  # ask for the next chunk when remaining <= threshold * chunk
    merge: str = "weighted"
    blend_old: float = 0.3  # `weighted`: weight of the older prediction (LeRobot: 0.3 old + 0.7 new)
    ensemble_m: float = 0.01  # `ensemble`: ACT's exp(-m * i) weights, i = 0 the oldest prediction
    max_frame_age_s: float = 1.0  # never execute a prediction computed from an older frame
    request_retry_s: float = 0.1  # after a failed request (camera, link, service), wait before asking again
    spin_s: float = 0.0005  # sleep to deadline - spin_s, then poll: sub-millisecond wake-up on a loaded host
    # While the ticker runs, Python's GIL switch interval (default 5 ms) bounds how late the ticker thread
    # gets the GIL back from the physics/encoding threads; 1 ms keeps tick jitter well under 5 ms. None: leave it.
    gil_switch_interval_s: float | None = 0.001
    # SCHED_FIFO priority (1-99) for the ticker thread while it runs, as real-time control loops use on Linux;
    # None: normal scheduling. Needs CAP_SYS_NICE (root, or a container allowed to); refused -> a warning.
    # Only the ticker: the inference workers it starts go back to the scheduling the ticker had before.
    rt_priority: int | None = None

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"executor: {name} must be finite and > 0, got {v!r}")

        for name in ("control_hz", "max_frame_age_s", "request_retry_s"):
            positive(name)
        if not (math.isfinite(self.request_threshold) and 0.0 <= self.request_threshold <= 1.0):
            raise ConfigError(
                f"executor: request_threshold must be in [0, 1] (a fraction of the chunk), got {self.request_threshold!r}"
            )
        if self.merge not in MERGE_MODES:
            raise ConfigError(f"executor: merge must be one of {MERGE_MODES}, got {self.merge!r}")
        if not (math.isfinite(self.blend_old) and 0.0 <= self.blend_old < 1.0):
            raise ConfigError(f"executor: blend_old must be in [0, 1), got {self.blend_old!r}")
        if not (math.isfinite(self.ensemble_m) and self.ensemble_m >= 0.0):
            raise ConfigError(f"executor: ensemble_m must be finite and >= 0, got {self.ensemble_m!r}")
        r = self.rt_priority
        if r is not None and (isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= 99):
            raise ConfigError(f"executor: rt_priority must be an integer in 1..99 or None, got {r!r}")
        g = self.gil_switch_interval_s
        if g is not None and not (math.isfinite(g) and 0 < g <= 0.1):
            raise ConfigError(f"executor: gil_switch_interval_s must be in (0, 0.1] or None, got {g!r}")
        if not (math.isfinite(self.spin_s) and 0.0 <= self.spin_s < 1.0 / self.control_hz):
            raise ConfigError(f"executor: spin_s must be in [0, 1/control_hz), got {self.spin_s!r}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.control_hz)


@dataclass
class TickRecord:
    """What one control tick did: the action sent (None: held) and how old its source frames were."""

    tick: int
    stamp_ns: int
    action: np.ndarray | None
    frame_age_ms: float | None = None  # age of the OLDEST frame that contributed to the action
    n_predictions: int = 0
    late_ms: float = 0.0


@dataclass
class ExecutorStats:
    """Counters a user looks at after a run (and the benchmark prints)."""

    ticks: int = 0
    missed_ticks: int = 0
    executed_ticks: int = 0
    idle_ticks: int = 0  # ticks with no fresh action after the first action was executed
    hold_ticks: int = 0  # every tick without an action (before the first chunk too)
    requests: int = 0
    chunks: int = 0
    chunks_stale: int = 0  # chunks that arrived with nothing fresh left to run
    request_errors: int = 0
    last_error: str = ""
    clock_steps: int = 0  # wall-clock jumps (e.g. NTP setting the clock) that re-anchored the tick grid
    # the last STATS_WINDOW samples of each (a run of days must not grow without bound): how late each tick
    # woke, how long its work took (on_tick included), and frame capture -> chunk merged
    late_ms: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))
    work_ms: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))

    def summary(self) -> dict[str, float | int | str]:
        late = np.asarray(self.late_ms or [0.0])
        work = np.asarray(self.work_ms or [0.0])
        lat = np.asarray(self.latency_ms or [math.nan])
        return {
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "executed_ticks": self.executed_ticks,
            "idle_ticks": self.idle_ticks,
            "hold_ticks": self.hold_ticks,
            "requests": self.requests,
            "chunks": self.chunks,
            "chunks_stale": self.chunks_stale,
            "request_errors": self.request_errors,
            "clock_steps": self.clock_steps,
            "jitter_ms_p50": float(np.percentile(late, 50)),
            "jitter_ms_p99": float(np.percentile(late, 99)),
            "jitter_ms_max": float(late.max()),
            "tick_work_ms_p50": float(np.percentile(work, 50)),
            "tick_work_ms_p99": float(np.percentile(work, 99)),
            "chunk_latency_ms_p50": float(np.nanpercentile(lat, 50)) if self.latency_ms else math.nan,
            "chunk_latency_ms_p99": float(np.nanpercentile(lat, 99)) if self.latency_ms else math.nan,
        }


@dataclass
class _Prediction:
    frame_stamp_ns: int
    order: int  # arrival order of its chunk: merging is oldest first
    action: np.ndarray


class ChunkExecutor:
    """Executes chunks from any :class:`Policy` on a robot given by two callables.

    ``get_observation()`` returns the current :class:`Observation` (its ``stamp_ns`` is the capture time, wall
    clock ns) or raises an :class:`Nr3dError` (camera stopped, state missing); it runs in the worker thread.
    ``send_target(q)`` receives each action (robot units). ``hold()``, if given, is called on each tick without
    a fresh action; otherwise nothing is sent and the bridge's watchdog holds. ``on_tick()``, if given, runs at
    the end of every tick (e.g. one bridge control cycle when bridge and executor share a process).
    """

    def __init__(
        self,
        policy: Policy,
        get_observation: Callable[[], Observation],
        send_target: Callable[[np.ndarray], None],
        config: ExecutorConfig | None = None,
        *,
        hold: Callable[[], None] | None = None,
        on_tick: Callable[[], None] | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        keep_records: int = 100_000,
    ) -> None:
        self.policy = policy
        self.config = config or ExecutorConfig()
        self.spec = policy.spec
        self._get_observation = get_observation
        self._send_target = send_target
        self._hold = hold
        self._on_tick = on_tick
        self._clock_ns = clock_ns
        self._keep_records = keep_records
        # chunk step i is meant for frame_stamp + i / fps; the policy's fps may differ from the control rate
        self._step_ns = 1e9 / self.spec.fps
        self.chunk_ticks = max(1, round(self.spec.chunk_size * self.config.control_hz / self.spec.fps))
        self._lock = threading.Lock()
        self._plan: dict[int, list[_Prediction]] = {}  # absolute tick number -> predictions for it
        self._order = 0
        self._inflight = threading.Event()
        self._worker: threading.Thread | None = None
        # the ticker's scheduling before run() raised it (None: not raised); workers start by returning to it
        self._worker_sched: tuple[int, os.sched_param] | None = None
        self._sched_warned = False
        self._retry_after_ns = 0
        self._failing = 0  # consecutive failed requests (logged once per reason in a run of failures)
        self._failing_reasons: set[str] = set()  # the reasons logged in this run of failures
        self._t0_ns: int | None = None  # wall time of tick 0: ticks are t0 + k * period
        self._tick = 0
        self._running = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: Exception | None = None  # what stopped the background ticker early (start/stop)
        self.stats = ExecutorStats()
        self.records: list[TickRecord] = []

    # --- the plan ----------------------------------------------------------------------------------------

    def _tick_of(self, stamp_ns: int) -> int:
        """The first tick at or after wall time ``stamp_ns``."""
        assert self._t0_ns is not None
        return math.ceil((stamp_ns - self._t0_ns) / self.config.period_ns - 1e-9)

    def _anchor(self, tick: int, wall_ns: int) -> None:
        """Put tick ``tick`` at wall time ``wall_ns`` and drop the plan, whose instants were for the old grid
        (call with the lock held)."""
        self._t0_ns = wall_ns - tick * self.config.period_ns
        self._plan.clear()

    def _tick_time(self, k: int) -> int:
        assert self._t0_ns is not None
        return self._t0_ns + k * self.config.period_ns

    def add_chunk(self, chunk: ActionChunk, frame_stamp_ns: int, now_ns: int | None = None) -> int:
        """Merge a returned chunk into the plan, aligned to its frame's capture time; returns ticks added.

        Only ticks from ``now`` on are filled, with the chunk step nearest in time (step i at
        ``frame_stamp + i / fps``), and only while the frame is at most ``max_frame_age_s`` old at that tick.
        """
        now = self._clock_ns() if now_ns is None else now_ns
        a = np.asarray(chunk.actions, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != self.spec.action_dim or not np.all(np.isfinite(a)):
            raise Nr3dError(
                f"executor: chunk of shape {a.shape} (finite: {bool(np.all(np.isfinite(a)))}) does not match"
                f" the policy's (chunk, {self.spec.action_dim}) finite actions; refusing it"
            )
        if chunk.names and tuple(chunk.names) != tuple(self.spec.action_names):
            raise Nr3dError(
                f"executor: chunk actions are named {list(chunk.names)}, the policy's are"
                f" {list(self.spec.action_names)}; refusing it"
            )
        max_age_ns = self.config.max_frame_age_s * 1e9
        if frame_stamp_ns - now > max_age_ns:  # else its first step would repeat until the stamp comes round
            raise Nr3dError(
                f"executor: the chunk's frame is stamped {(frame_stamp_ns - now) / 1e9:.3f} s ahead of this"
                f" host's clock (more than max_frame_age_s={self.config.max_frame_age_s}); refusing it:"
                " synchronise the camera's and this host's clocks"
            )
        with self._lock:
            if self._t0_ns is None:
                self._t0_ns = now
            order = self._order
            self._order += 1
            added = 0
            k = max(self._tick_of(now), self._tick)
            while True:
                t = self._tick_time(k)
                if t - frame_stamp_ns > max_age_ns:
                    break
                i = max(0, round((t - frame_stamp_ns) / self._step_ns))
                if i >= a.shape[0]:
                    break
                self._plan.setdefault(k, []).append(_Prediction(frame_stamp_ns, order, a[i]))
                added += 1
                k += 1
            self.stats.chunks += 1
            if added == 0:
                self.stats.chunks_stale += 1
            else:
                self.stats.latency_ms.append((now - frame_stamp_ns) / 1e6)
        return added

    def _fresh(self, k: int, at_ns: int | None = None) -> list[_Prediction]:
        """Predictions for tick ``k`` whose frame is at most max age old at ``at_ns`` (default: k's time)."""
        t = self._tick_time(k) if at_ns is None else max(at_ns, self._tick_time(k))
        max_age_ns = self.config.max_frame_age_s * 1e9
        return [p for p in self._plan.get(k, ()) if t - p.frame_stamp_ns <= max_age_ns]

    def remaining_ticks(self, from_tick: int | None = None) -> int:
        """Consecutive ticks from ``from_tick`` (default: the current tick) that have a fresh prediction."""
        with self._lock:
            if self._t0_ns is None:
                return 0
            k0 = self._tick if from_tick is None else from_tick
            n = 0
            while self._fresh(k0 + n):
                n += 1
            return n

    def _merge(self, preds: list[_Prediction]) -> np.ndarray:
        preds = sorted(preds, key=lambda p: p.order)  # oldest first
        mode = self.config.merge
        if mode == "latest":
            return preds[-1].action.copy()
        if mode == "weighted":
            acc = preds[0].action.astype(np.float64)
            w = self.config.blend_old
            for p in preds[1:]:
                acc = w * acc + (1.0 - w) * p.action
            return acc.astype(np.float32)
        # ACT temporal ensembling: w_i = exp(-m * i), i = 0 the oldest prediction
        stack = np.stack([p.action for p in preds]).astype(np.float64)  # (n, A)
        w = np.exp(-self.config.ensemble_m * np.arange(len(preds)))
        return ((w[:, None] * stack).sum(0) / w.sum()).astype(np.float32)

    # --- asynchronous requests ----------------------------------------------------------------------------

    @property
    def inflight(self) -> bool:
        return self._inflight.is_set()

    def wait_request(self, timeout_s: float = 10.0) -> bool:
        """Wait until no request is in flight (tests and lockstep use); True when idle."""
        w = self._worker
        if w is not None:
            w.join(timeout_s)
            return not w.is_alive()
        return True

    def _request(self) -> None:
        self._inflight.set()
        self.stats.requests += 1
        self._worker = threading.Thread(
            target=self._infer_once, args=(self._worker_sched,), name="nr3d-executor-infer", daemon=True
        )
        self._worker.start()

    def _infer_once(self, sched: tuple[int, os.sched_param] | None = None) -> None:
        if sched is not None:
            self._normal_priority(sched)
        try:
            obs = self._get_observation()
            if not obs.stamp_ns:  # its chunk could not be placed in time: every one would be dropped as stale
                raise Nr3dError(
                    "executor: the observation has no capture time (stamp_ns 0); expected get_observation() to"
                    " stamp it with time.time_ns() when its images were taken"
                )
            chunk = self.policy.infer(obs)
            if chunk.frame_stamp_ns and obs.stamp_ns and chunk.frame_stamp_ns != obs.stamp_ns:
                raise Nr3dError(  # aligned to this frame's stamp, another frame's actions would pass as fresh
                    f"executor: the chunk answers the frame captured at {chunk.frame_stamp_ns} ns (seq"
                    f" {chunk.seq}), not this one ({obs.stamp_ns} ns, seq {obs.seq}); refusing it"
                )
            self.add_chunk(chunk, obs.stamp_ns)
        except Nr3dError as e:  # camera stopped, link down, service refused: no chunk, hold, retry later
            self._failed(e, expected=True)
        except Exception as e:  # a bug below us must not kill the worker silently: report and hold
            self._failed(e, expected=False)
        else:
            if self._failing:
                log.warning("executor: chunks again after %d failed requests", self._failing)
                self._failing = 0
                self._failing_reasons.clear()
        finally:
            self._inflight.clear()

    def _normal_priority(self, sched: tuple[int, os.sched_param]) -> None:
        """Put this (worker) thread back on ``sched``: a Linux thread inherits the scheduling policy and priority
        of the thread that creates it, so a worker started by the SCHED_FIFO ticker would otherwise run inference
        (camera reads, JPEG, the network) at real-time priority, competing with the ticker it must never delay."""
        try:
            if (os.sched_getscheduler(0), os.sched_getparam(0)) != sched:
                os.sched_setscheduler(0, *sched)
        except OSError as e:  # lowering one's own priority is normally allowed; report a refusal once
            if not self._sched_warned:
                self._sched_warned = True
                log.warning("executor: could not return the inference worker to normal scheduling: %s", e)

    def _failed(self, e: Exception, expected: bool) -> None:
        self.stats.request_errors += 1
        self.stats.last_error = f"{type(e).__name__}: {e}"
        self._retry_after_ns = self._clock_ns() + round(self.config.request_retry_s * 1e9)
        # a run of failures is reported once per reason, not every retry; numbers (ages, seconds) do not make a
        # new reason, but another cause does: "no arm state" then "the bridge reports 'fault: ...'"
        reason = re.sub(r"\d+(\.\d+)?", "#", self.stats.last_error)
        if not expected:
            log.error("executor: request failed unexpectedly: %s", self.stats.last_error, exc_info=e)
        elif reason not in self._failing_reasons:
            log.warning("executor: no chunk, holding (%s); retrying every %.2f s", self.stats.last_error,
                        self.config.request_retry_s)  # fmt: skip
        self._failing_reasons.add(reason)
        self._failing += 1

    # --- one control tick -----------------------------------------------------------------------------------

    def step(self, now_ns: int | None = None, late_ms: float = 0.0) -> TickRecord:
        """Run control tick number ``self._tick``: execute the merged fresh action or hold, maybe ask for more."""
        now = self._clock_ns() if now_ns is None else now_ns
        with self._lock:
            if self._t0_ns is None:
                self._t0_ns = now
            k = self._tick
            preds = self._fresh(k, now)  # aged at the real execution time: a late tick must not run stale
            for old in [j for j in self._plan if j <= k]:
                del self._plan[old]
        rec = TickRecord(tick=k, stamp_ns=now, action=None, late_ms=late_ms)
        if preds:
            rec.action = self._merge(preds)
            rec.n_predictions = len(preds)
            rec.frame_age_ms = (now - min(p.frame_stamp_ns for p in preds)) / 1e6
            self._send_target(rec.action)
            self._running = True
            self.stats.executed_ticks += 1
        else:
            self.stats.hold_ticks += 1
            if self._running:
                self.stats.idle_ticks += 1
            if self._hold is not None:
                self._hold()
        # what is left counts from the next tick on; ask early enough that inference overlaps execution
        if (
            not self._inflight.is_set()
            and now >= self._retry_after_ns
            and self.remaining_ticks(k + 1) <= self.config.request_threshold * self.chunk_ticks
        ):
            self._request()
        self.stats.ticks += 1
        self.stats.late_ms.append(late_ms)
        if len(self.records) < self._keep_records:
            self.records.append(rec)
        if self._on_tick is not None:
            self._on_tick()
        with self._lock:
            self._tick += 1
        return rec

    # --- the real-time ticker -------------------------------------------------------------------------------

    def run(self, duration_s: float | None = None, until: Callable[[], bool] | None = None) -> ExecutorStats:
        """Tick at ``control_hz`` against absolute deadlines until ``duration_s``, ``until()`` or :meth:`stop`.

        Sleeping to absolute deadlines keeps the rate exact (no drift); a tick that wakes more than one period
        late skips the deadlines it missed (counted in ``missed_ticks``) rather than bursting to catch up.
        """
        period = self.config.period_ns
        start = time.monotonic_ns()
        wall0 = self._clock_ns()
        with self._lock:
            # anchor the tick grid to now; a plan made before a pause would be misaligned, so drop it
            base_tick = self._tick
            if self._t0_ns is None or abs(self._tick_time(base_tick) - wall0) > period:
                self._anchor(base_tick, wall0)
            wall_base = self._tick_time(base_tick)
        deadline = start
        end = None if duration_s is None else start + round(duration_s * 1e9)
        old_switch = sys.getswitchinterval()
        if self.config.gil_switch_interval_s is not None:
            sys.setswitchinterval(self.config.gil_switch_interval_s)
        old_sched = self._set_realtime()
        self._worker_sched = old_sched  # workers created by this raised thread drop back to what it had
        try:
            self._tick_loop(deadline, end, period, base_tick, wall_base, until)
        finally:
            self._worker_sched = None
            sys.setswitchinterval(old_switch)
            if old_sched is not None:
                os.sched_setscheduler(0, *old_sched)
        return self.stats

    def _set_realtime(self) -> tuple[int, os.sched_param] | None:
        """SCHED_FIFO for the calling thread (Linux: pid 0 is this thread); returns what to restore (None: not
        raised). Threads this one creates inherit it: :meth:`_infer_once` undoes that in the workers."""
        prio = self.config.rt_priority
        if prio is None or not hasattr(os, "sched_setscheduler"):
            return None
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            return old
        except OSError as e:
            log.warning(
                "executor: SCHED_FIFO priority %d refused (%s); ticking with normal scheduling", prio, e
            )
            return None

    def _tick_loop(
        self,
        deadline: int,
        end: int | None,
        period: int,
        base_tick: int,
        wall_base: int,
        until: Callable[[], bool] | None,
    ) -> None:
        while not self._stop.is_set():
            if end is not None and deadline >= end:
                break
            self._sleep_until(deadline)
            now_mono = time.monotonic_ns()
            late = now_mono - deadline
            if late >= period:  # skip whole periods we slept through
                skipped = late // period
                self.stats.missed_ticks += int(skipped)
                with self._lock:
                    self._tick += int(skipped)
                deadline += skipped * period
                late -= skipped * period
            # the plan's tick times are wall-clock: keep tick k at wall_base + (k - base) * period
            wall = wall_base + (self._tick - base_tick) * period + late
            actual = self._clock_ns()
            if abs(actual - wall) > CLOCK_STEP_S * 1e9:
                # frames are stamped with the new clock: a plan on the old grid would run nothing (a step
                # forward) or run actions late (back); hold until the next chunk on the new grid
                log.warning(
                    "executor: the wall clock jumped %+.3f s; re-anchoring the tick grid, plan dropped",
                    (actual - wall) / 1e9,
                )
                self.stats.clock_steps += 1
                with self._lock:
                    base_tick, wall_base = self._tick, actual - late
                    self._anchor(base_tick, wall_base)
                wall = actual
            self.step(now_ns=wall, late_ms=late / 1e6)
            self.stats.work_ms.append((time.monotonic_ns() - now_mono) / 1e6)
            deadline += period
            if until is not None and until():
                break

    def _sleep_until(self, deadline_ns: int) -> None:
        spin = round(self.config.spin_s * 1e9)
        while True:
            left = deadline_ns - time.monotonic_ns()
            if left <= 0:
                return
            if left > spin:
                time.sleep((left - spin) / 1e9)
            else:
                time.sleep(0)  # yield while polling the last fraction of a millisecond

    def start(self, duration_s: float | None = None) -> None:
        """Run the ticker in a background thread (see :meth:`run`)."""
        if self._thread is not None and self._thread.is_alive():
            raise Nr3dError("executor: already running")
        self._stop.clear()
        self.error = None
        self._thread = threading.Thread(
            target=self._run_background, args=(duration_s,), name="nr3d-executor", daemon=True
        )
        self._thread.start()

    def _run_background(self, duration_s: float | None) -> None:
        try:
            self.run(duration_s)
        except Exception as e:  # kept for stop(): a ticker that dies must not look like one that finished
            self.error = e
            log.error("executor: the ticker stopped: %s: %s", type(e).__name__, e)

    def stop(self, timeout_s: float = 5.0) -> ExecutorStats:
        """Stop the background ticker; re-raises the error that stopped it early, if one did."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.wait_request(timeout_s)
        err, self.error = self.error, None
        if err is not None:
            raise err
        return self.stats

    def reset(self) -> None:
        """Forget the plan (a new episode); the policy is reset too."""
        self.wait_request()
        with self._lock:
            self._plan.clear()
            self._t0_ns = None
            self._tick = 0
            self._running = False
            self._retry_after_ns = 0
        self.stats = ExecutorStats()
        self.records = []
        self.policy.reset()


__all__ = ["MERGE_MODES", "ChunkExecutor", "ExecutorConfig", "ExecutorStats", "TickRecord"]
