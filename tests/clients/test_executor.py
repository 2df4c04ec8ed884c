"""The chunk executor: time alignment, merging, ensembling, staleness, holding, request threshold.

The logic tests drive ``step`` with a controlled wall clock and a deterministic local policy that implements
the ``Policy`` interface (its action step i of call n is ``[n, i]``, so every executed action says which
chunk and which step it came from). The last tests run the real-time ticker.
"""

from __future__ import annotations

import itertools
import os
import threading
import time

import numpy as np
import pytest
from nr3d_clients.executor import ChunkExecutor, ExecutorConfig

from nr3d_serve.errors import ConfigError, InputError, SafetyError, TransportError
from nr3d_serve.spec import ActionChunk, CameraSpec, Observation, PolicySpec

PERIOD = round(1e9 / 30)
T0 = 1_700_000_000_000_000_000


def make_spec(chunk: int = 10, fps: float = 30.0) -> PolicySpec:
    return PolicySpec(
        cameras=(CameraSpec("front", 8, 8),),
        state_names=("a", "b"),
        action_names=("a", "b"),
        action_kinds=("continuous", "continuous"),
        chunk_size=chunk,
        fps=fps,
    )


class TaggedPolicy:
    """Call n returns actions[i] = (n, i); optionally sleeps to model inference time."""

    def __init__(self, spec: PolicySpec, delay_s: float = 0.0) -> None:
        self.spec = spec
        self.delay_s = delay_s
        self.calls = 0
        self.frames: list[int] = []

    def infer(self, obs: Observation) -> ActionChunk:
        if self.delay_s:
            time.sleep(self.delay_s)
        n = self.calls
        self.calls += 1
        self.frames.append(obs.stamp_ns)
        a = np.stack(
            [np.full(self.spec.chunk_size, n, np.float32), np.arange(self.spec.chunk_size, dtype=np.float32)],
            1,
        )
        return ActionChunk(actions=a, names=self.spec.action_names, seq=obs.seq, frame_stamp_ns=obs.stamp_ns)

    def reset(self) -> None:
        self.calls = 0


class Clock:
    def __init__(self, t: int = T0) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def make_executor(policy, clock, sent, **cfg):
    def observe() -> Observation:
        return Observation(
            images={"front": np.zeros((8, 8, 3), np.uint8)}, state=np.zeros(2), stamp_ns=clock()
        )

    return ChunkExecutor(
        policy, observe, sent.append, ExecutorConfig(**cfg), clock_ns=clock, keep_records=1000
    )


def tick(ex: ChunkExecutor, clock: Clock, n: int = 1):
    recs = []
    for _ in range(n):
        recs.append(ex.step(now_ns=clock()))
        assert ex.wait_request(5.0)
        clock.t += PERIOD
    return recs


def test_chunk_steps_align_to_the_frame_capture_time():
    clock, sent = Clock(), []
    ex = make_executor(TaggedPolicy(make_spec()), clock, sent, merge="latest")
    first = tick(ex, clock)[0]
    assert first.action is None  # nothing to run yet: the first tick holds and asks
    # the chunk was computed from a frame taken at tick 0, so tick k runs step k
    recs = tick(ex, clock, 4)
    assert [r.action.tolist() for r in recs] == [[0, 1], [0, 2], [0, 3], [0, 4]]


def test_late_chunk_skips_the_steps_that_are_already_past():
    clock, sent = Clock(), []
    spec = make_spec()
    ex = make_executor(TaggedPolicy(spec), clock, sent, merge="latest")
    chunk = TaggedPolicy(spec).infer(
        Observation(images={}, state=np.zeros(2), stamp_ns=T0 - 3 * PERIOD)  # captured 3 ticks ago
    )
    ex.add_chunk(chunk, T0 - 3 * PERIOD, now_ns=T0)
    rec = ex.step(now_ns=T0)
    assert rec.action.tolist() == [0, 3]
    assert rec.frame_age_ms == pytest.approx(3 * PERIOD / 1e6)


@pytest.mark.parametrize(
    ("merge", "expected"),
    [
        ("latest", [1, 0]),  # the newest chunk's step for that instant
        ("weighted", [0.3 * 0 + 0.7 * 1, 0.3 * 5 + 0.7 * 0]),
        (
            "ensemble",  # ACT: w_i = exp(-0.01 i), i = 0 the oldest
            [np.exp(-0.01) / (1 + np.exp(-0.01)), 5 / (1 + np.exp(-0.01))],
        ),
    ],
)
def test_overlapping_chunks_merge(merge, expected):
    clock, sent = Clock(), []
    spec = make_spec()
    ex = make_executor(TaggedPolicy(spec), clock, sent, merge=merge, request_threshold=0.0)
    p = TaggedPolicy(spec)
    old = p.infer(Observation(images={}, state=np.zeros(2), stamp_ns=T0))
    new = p.infer(Observation(images={}, state=np.zeros(2), stamp_ns=T0 + 5 * PERIOD))
    ex.add_chunk(old, T0, now_ns=T0)
    ex.add_chunk(new, T0 + 5 * PERIOD, now_ns=T0 + 5 * PERIOD)
    recs = [ex.step(now_ns=T0 + k * PERIOD) for k in range(6)]
    assert recs[4].action.tolist() == [0, 4]  # before the new frame only the old chunk covers the tick
    assert recs[5].n_predictions == 2
    np.testing.assert_allclose(recs[5].action, expected, rtol=1e-6)


def test_never_executes_a_chunk_from_a_frame_older_than_max_age_and_holds():
    clock, sent, holds = Clock(), [], []
    spec = make_spec(chunk=30)
    lag = {"ns": 400_000_000}

    def observe() -> Observation:  # a camera whose frames are `lag` old when read
        return Observation(images={}, state=np.zeros(2), stamp_ns=clock() - lag["ns"])

    ex = ChunkExecutor(
        TaggedPolicy(spec),
        observe,
        sent.append,
        ExecutorConfig(max_frame_age_s=0.3, merge="latest"),
        hold=lambda: holds.append(1),
        clock_ns=clock,
    )
    recs = tick(ex, clock, 10)
    assert all(r.action is None for r in recs) and sent == []  # 400 ms old frames: nothing runs
    assert len(holds) == 10 and ex.stats.chunks_stale >= 9
    lag["ns"] = 200_000_000
    recs = tick(ex, clock, 10)
    executed = [r for r in recs if r.action is not None]
    assert len(executed) >= 9 and len(sent) == len(executed)
    assert max(r.frame_age_ms for r in executed) <= 300.0
    # each chunk arrives during the tick that asked and runs from the next one, 200 + 33 ms after its frame:
    # the step executed is the one meant for that instant, step 7
    assert {float(r.action[1]) for r in executed} == {7.0}


def test_requests_next_chunk_at_the_threshold_while_the_current_one_runs():
    clock, sent = Clock(), []
    policy = TaggedPolicy(make_spec(chunk=10))
    ex = make_executor(policy, clock, sent, merge="latest", request_threshold=0.5)
    recs = tick(ex, clock, 12)
    # tick 0 asks; chunk 0 covers ticks 1..9; after tick 4 five ticks remain (<= 0.5 * 10) -> second request
    assert policy.frames[1] == T0 + 4 * PERIOD
    assert recs[5].n_predictions == 2  # chunk 1 overlaps chunk 0 from tick 5 on
    assert ex.stats.idle_ticks == 0
    assert all(r.action is not None for r in recs[1:])


def test_camera_that_stops_delivering_stops_the_requests_and_holds():
    clock, sent = Clock(), []
    spec = make_spec(chunk=10)
    policy = TaggedPolicy(spec)
    alive = {"camera": True}

    def observe() -> Observation:
        if not alive["camera"]:
            raise TransportError("camera 'front' delivered no frame within 1.0 s")
        return Observation(images={}, state=np.zeros(2), stamp_ns=clock())

    ex = ChunkExecutor(
        policy, observe, sent.append, ExecutorConfig(merge="latest", request_retry_s=0.2), clock_ns=clock
    )
    tick(ex, clock, 3)
    alive["camera"] = False
    recs = tick(ex, clock, 30)
    calls = policy.calls
    assert all(r.action is None for r in recs[-15:])  # the plan ran out: holding, nothing sent
    assert ex.stats.request_errors >= 2 and "camera 'front'" in ex.stats.last_error
    assert policy.calls == calls  # no inference without a frame
    n_sent = len(sent)
    alive["camera"] = True
    tick(ex, clock, 10)
    assert len(sent) > n_sent  # resumes once frames come again


def test_bad_chunks_are_refused():
    clock, sent = Clock(), []
    ex = make_executor(TaggedPolicy(make_spec()), clock, sent)
    bad = ActionChunk(actions=np.full((10, 2), np.nan, np.float32), names=("a", "b"))
    with pytest.raises(Exception, match="refusing"):
        ex.add_chunk(bad, T0, now_ns=T0)
    wrong = ActionChunk(actions=np.zeros((10, 3), np.float32), names=("a", "b", "c"))
    with pytest.raises(Exception, match=r"\(chunk, 2\)"):
        ex.add_chunk(wrong, T0, now_ns=T0)
    renamed = ActionChunk(actions=np.zeros((10, 2), np.float32), names=("b", "a"))
    with pytest.raises(Exception, match=r"named \['b', 'a'\]"):
        ex.add_chunk(renamed, T0, now_ns=T0)
    assert ex.step(now_ns=T0).action is None and sent == []


@pytest.mark.parametrize(
    "kwargs",
    [
        {"control_hz": 0},
        {"control_hz": float("nan")},
        {"request_threshold": 1.5},
        {"merge": "average"},
        {"blend_old": 1.0},
        {"max_frame_age_s": -1},
        {"ensemble_m": float("inf")},
    ],
)
def test_invalid_config_is_refused_quoting_the_value(kwargs):
    (name, value), *_ = kwargs.items()
    with pytest.raises(ConfigError, match=name) as e:
        ExecutorConfig(**kwargs)
    assert repr(value) in str(e.value)


def test_realtime_ticker_runs_chunks_without_idle_ticks_and_fresh_frames():
    """30 Hz for 1.5 s with 60 ms inference in the worker thread: the ticker never waits for inference."""
    spec = make_spec(chunk=15)
    policy = TaggedPolicy(spec, delay_s=0.06)
    sent: list[np.ndarray] = []

    def observe() -> Observation:
        return Observation(images={}, state=np.zeros(2), stamp_ns=time.time_ns())

    ex = ChunkExecutor(policy, observe, sent.append, ExecutorConfig(merge="latest", max_frame_age_s=0.6))
    stats = ex.run(duration_s=1.5)
    assert 40 <= stats.ticks + stats.missed_ticks <= 46
    assert policy.calls >= 4  # several chunks, requested while the previous ran
    first = next(i for i, r in enumerate(ex.records) if r.action is not None)
    assert all(r.action is not None for r in ex.records[first:])
    assert stats.idle_ticks == 0
    assert max(r.frame_age_ms for r in ex.records[first:]) <= 600.0
    # chunk steps advance with time: the step index executed grows by one per tick within one chunk
    steps = [(r.action[0], r.action[1]) for r in ex.records[first:]]
    for (c0, s0), (c1, s1) in itertools.pairwise(steps):
        assert c1 > c0 or s1 >= s0


def test_a_ticker_stopped_by_an_error_says_so_when_stopped():
    """A target the robot refuses ends the background ticker: stop() raises it instead of returning stats."""
    spec = make_spec(chunk=5)

    def refuse(q: np.ndarray) -> None:
        raise SafetyError(f"target {q.tolist()} refused")

    def observe() -> Observation:
        return Observation(images={}, state=np.zeros(2), stamp_ns=time.time_ns())

    ex = ChunkExecutor(TaggedPolicy(spec), observe, refuse, ExecutorConfig(max_frame_age_s=0.6))
    ex.start(duration_s=5.0)
    deadline = time.monotonic() + 5
    while ex.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(ex.error, SafetyError)
    with pytest.raises(SafetyError, match="refused"):
        ex.stop()
    assert ex.error is None and ex.stop() is ex.stats  # reported once; a second stop() just returns


def test_a_run_of_failures_is_logged_once_per_reason(caplog):
    """Retries are not logged one by one, but a new reason is: a user whose camera first saw no arm state and
    then a faulted bridge must read the fault, not only the first message."""
    clock = Clock()
    fault = TransportError("the bridge reports 'fault: motor 1 over-current'; not asking for actions")
    errors = itertools.chain(
        [TransportError(f"arm state is {a} s old") for a in ("0.31", "0.52", "0.73")], itertools.repeat(fault)
    )

    def observe() -> Observation:
        raise next(errors)

    ex = ChunkExecutor(
        TaggedPolicy(make_spec()),
        observe,
        lambda a: None,
        ExecutorConfig(request_retry_s=0.05),
        clock_ns=clock,
    )
    with caplog.at_level("WARNING", logger="nr3d_clients.executor"):
        tick(ex, clock, 60)
    logged = [r.getMessage() for r in caplog.records if "no chunk, holding" in r.getMessage()]
    assert ex.stats.request_errors >= 6
    assert len(logged) == 2, logged  # the ages differ only in their numbers: one reason
    assert "0.31 s old" in logged[0] and "fault: motor 1 over-current" in logged[1]
    # two causes that alternate are still two reasons, not a warning per retry
    caplog.clear()
    errors = itertools.cycle([TransportError("no arm state yet"), TransportError("camera 'top': no frame")])
    with caplog.at_level("WARNING", logger="nr3d_clients.executor"):
        tick(ex, clock, 60)
    logged = [r.getMessage() for r in caplog.records if "no chunk, holding" in r.getMessage()]
    assert ex.stats.request_errors >= 20 and len(logged) == 2, logged


def test_failing_policy_is_reported_and_the_arm_holds():
    class Refusing(TaggedPolicy):
        def infer(self, obs):
            raise InputError("wrong state length 3, expected 2")

    sent: list[np.ndarray] = []
    ex = ChunkExecutor(
        Refusing(make_spec()),
        lambda: Observation(images={}, state=np.zeros(2), stamp_ns=time.time_ns()),
        sent.append,
        ExecutorConfig(request_retry_s=0.05),
    )
    t = threading.Thread(target=ex.run, args=(0.4,))
    t.start()
    t.join(5)
    assert sent == [] and ex.stats.executed_ticks == 0
    assert ex.stats.request_errors >= 2 and "wrong state length" in ex.stats.last_error


def test_a_late_tick_does_not_run_a_prediction_that_went_stale_meanwhile():
    clock, sent = Clock(), []
    spec = make_spec(chunk=30)
    ex = make_executor(TaggedPolicy(spec), clock, sent, merge="latest", max_frame_age_s=0.1)
    chunk = TaggedPolicy(spec).infer(Observation(images={}, state=np.zeros(2), stamp_ns=T0))
    ex.add_chunk(chunk, T0, now_ns=T0)
    assert all(ex.step(now_ns=T0 + k * PERIOD).action is not None for k in range(3))
    # tick 3 is scheduled 99.99 ms after the frame (fresh) but the ticker wakes 5 ms late: now it is stale
    late = ex.step(now_ns=T0 + 3 * PERIOD + 5_000_000)
    assert late.action is None and len(sent) == 3


def test_a_plan_made_before_a_pause_is_dropped_when_the_ticker_starts_again():
    """step() for a few ticks, a 0.4 s pause, then run(): the old chunk's steps were meant for instants 0.4 s
    ago. Still younger than max_frame_age_s, they would run 0.4 s behind the arm; the ticker drops them and
    runs only chunks computed after it started."""
    clock, sent = Clock(), []
    ex = make_executor(TaggedPolicy(make_spec(chunk=30)), clock, sent, merge="latest")
    assert [r.action is not None for r in tick(ex, clock, 3)] == [False, True, True]  # chunk 0 runs
    clock.t += 400_000_000
    ex.run(duration_s=0.1)
    ex.stop()
    resumed = [r.action.tolist() for r in ex.records[3:] if r.action is not None]
    assert all(a[0] >= 1 for a in resumed), resumed


def test_a_policy_at_another_rate_is_resampled_to_the_control_ticks():
    clock, sent = Clock(), []
    spec = make_spec(chunk=4, fps=10.0)  # one step per 100 ms, the executor ticks every 33 ms
    ex = make_executor(TaggedPolicy(spec), clock, sent, merge="latest", request_threshold=0.0)
    assert ex.chunk_ticks == 12
    ex.add_chunk(
        TaggedPolicy(spec).infer(Observation(images={}, state=np.zeros(2), stamp_ns=T0)), T0, now_ns=T0
    )
    steps = [ex.step(now_ns=T0 + k * PERIOD).action[1] for k in range(11)]
    # nearest step in time: ticks at 0, 33, 67, 100, ... ms run steps 0, 0, 1, 1, 1, 2, ...
    assert steps == [0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]


def test_the_ticker_counts_missed_ticks_instead_of_bursting():
    sent: list[np.ndarray] = []
    stall = {"once": True}

    def on_tick() -> None:
        if stall["once"]:
            stall["once"] = False
            time.sleep(0.12)  # one tick's work overruns by ~3.5 periods

    ex = ChunkExecutor(
        TaggedPolicy(make_spec(chunk=60)),
        lambda: Observation(images={}, state=np.zeros(2), stamp_ns=time.time_ns()),
        sent.append,
        ExecutorConfig(merge="latest"),
        on_tick=on_tick,
    )
    stats = ex.run(duration_s=0.6)
    ex.stop()
    # the stall's deadlines are skipped right after it (tick 0); read from the records, so another stall of a
    # loaded host elsewhere in the run does not change what is checked
    gaps = [b.tick - a.tick - 1 for a, b in itertools.pairwise(ex.records)]
    assert 2 <= gaps[0] <= 4, gaps
    assert stats.missed_ticks == sum(gaps)  # every missed tick counted, none run late in a burst
    assert stats.ticks + stats.missed_ticks in range(17, 20)  # 0.6 s at 30 Hz, the schedule kept
    assert max(stats.late_ms) < 33.4  # after skipping, the next tick is on its own deadline again


class BatchTickerExecutor(ChunkExecutor):
    """The ticker raised to SCHED_BATCH instead of SCHED_FIFO: a policy change that needs no privilege, so the
    inheritance by the workers shows on any Linux host. Everything else is the real executor."""

    def _set_realtime(self) -> tuple[int, os.sched_param] | None:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        return old


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="needs os.sched_setscheduler (Linux)")
@pytest.mark.parametrize("raised", ["SCHED_FIFO", "SCHED_BATCH"])
def test_only_the_ticker_runs_at_its_raised_priority_not_the_inference_workers_it_starts(raised):
    """Linux threads inherit the scheduling of the thread that creates them, and the workers are created by the
    ticker: with --rt-priority they must still observe and infer at normal priority, never at the ticker's."""
    normal = (os.sched_getscheduler(0), os.sched_getparam(0))
    seen: dict[str, set[int]] = {"ticker": set(), "worker": set()}

    class Recording(TaggedPolicy):
        def infer(self, obs: Observation) -> ActionChunk:
            seen["worker"].add(os.sched_getscheduler(0))
            return super().infer(obs)

    def observe() -> Observation:
        seen["worker"].add(os.sched_getscheduler(0))
        return Observation(images={}, state=np.zeros(2), stamp_ns=time.time_ns())

    cls = ChunkExecutor if raised == "SCHED_FIFO" else BatchTickerExecutor
    policy = Recording(make_spec(chunk=6))
    ex = cls(
        policy,
        observe,
        lambda q: None,
        ExecutorConfig(merge="latest", rt_priority=1),
        on_tick=lambda: seen["ticker"].add(os.sched_getscheduler(0)),
    )
    ex.run(duration_s=0.4)
    ex.stop()
    if raised == "SCHED_FIFO" and seen["ticker"] != {os.SCHED_FIFO}:
        pytest.skip("SCHED_FIFO refused here (needs CAP_SYS_NICE); the SCHED_BATCH case covers the workers")
    assert seen["ticker"] == {getattr(os, raised)}  # the ticker did run raised
    assert policy.calls >= 2  # several workers, all started by the raised ticker
    assert seen["worker"] == {normal[0]}, f"workers ran under {seen['worker']}, expected {normal[0]} (normal)"
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == normal  # the caller's own is restored


def test_a_chunk_that_answers_another_frame_is_refused():
    """The plan ages a chunk by the stamp of the frame the executor sent; a policy (transport) that hands back
    the answer to another frame (the same seq from an earlier run, a late reply) must not have it run as fresh."""

    class Replaying(TaggedPolicy):
        def infer(self, obs: Observation) -> ActionChunk:
            c = super().infer(obs)
            c.frame_stamp_ns = obs.stamp_ns - 5_000_000_000  # computed from a frame 5 s old
            return c

    clock, sent = Clock(), []
    ex = make_executor(Replaying(make_spec()), clock, sent, merge="latest")
    recs = tick(ex, clock, 5)
    assert all(r.action is None for r in recs) and sent == []
    assert ex.stats.request_errors >= 1 and "answers the frame captured" in ex.stats.last_error


def test_a_chunk_from_a_frame_stamped_in_the_future_is_refused_not_repeated():
    """A camera whose clock runs a minute ahead: its chunk's first step would be repeated for a minute (and a
    stamp far enough ahead would fill the plan without end). More than max_frame_age_s ahead is refused with
    the reason; a small skew is accepted."""
    clock, sent = Clock(), []
    spec = make_spec()
    ex = make_executor(TaggedPolicy(spec), clock, sent, max_frame_age_s=0.5)
    ahead = ActionChunk(actions=np.zeros((10, 2), np.float32), names=("a", "b"))
    with pytest.raises(Exception, match=r"stamped 60\.000 s ahead"):
        ex.add_chunk(ahead, T0 + 60 * 10**9, now_ns=T0)
    assert ex.add_chunk(ahead, T0 + 10**8, now_ns=T0) > 0  # 0.1 s of skew still runs

    skewed = ChunkExecutor(
        TaggedPolicy(spec),
        lambda: Observation(images={}, state=np.zeros(2), stamp_ns=clock() + 60 * 10**9),
        sent.append,
        ExecutorConfig(),
        clock_ns=clock,
    )
    tick(skewed, clock, 5)
    assert sent == [] and skewed.stats.request_errors >= 1 and "ahead" in skewed.stats.last_error


def test_a_wall_clock_step_re_anchors_the_ticker_and_chunks_keep_running():
    """The host's wall clock jumps an hour forward mid-run (NTP on a board with no real-time clock): frames
    are stamped with the new clock, so a tick grid left on the old one would file every chunk an hour ahead
    and the arm would stop for good. The ticker notices, re-anchors once, and the chunks run again."""
    spec = make_spec(chunk=15)
    offset = [0]
    clock = lambda: time.time_ns() + offset[0]  # noqa: E731
    sent: list[np.ndarray] = []
    ex = ChunkExecutor(
        TaggedPolicy(spec, delay_s=0.02),
        lambda: Observation(images={}, state=np.zeros(2), stamp_ns=clock()),
        sent.append,
        ExecutorConfig(merge="latest", max_frame_age_s=0.6),
        clock_ns=clock,
    )
    ex.start(duration_s=1.2)
    time.sleep(0.4)
    before = len(sent)
    offset[0] = 3600 * 10**9
    time.sleep(1.0)
    ex.stop()
    assert before > 0 and ex.stats.clock_steps == 1
    assert len(sent) - before >= 10, (before, len(sent))  # about 24 ticks were left after the jump


def test_an_observation_without_a_capture_time_is_a_request_error_not_a_silent_stall():
    """A chunk answering stamp 0 could not be placed in time (every one would be dropped as stale, the arm never
    moving and nothing said): the request fails with the reason, and the arm holds."""
    clock, sent = Clock(), []
    ex = ChunkExecutor(
        TaggedPolicy(make_spec()),
        lambda: Observation(images={}, state=np.zeros(2)),  # stamp_ns left at 0
        sent.append,
        ExecutorConfig(),
        clock_ns=clock,
    )
    tick(ex, clock, 5)
    assert sent == [] and ex.stats.request_errors >= 1 and "no capture time" in ex.stats.last_error
    assert ex.policy.calls == 0  # not even sent
