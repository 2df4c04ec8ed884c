"""Prometheus metrics of the service, in a registry of its own (one per app, so tests can build several apps).

Exposed at ``GET /metrics``. Names are prefixed ``nr3d_``; ``transport`` is ``http`` or ``zenoh``.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# milliseconds: sub-millisecond decode up to slow CPU models
_MS_BUCKETS = (0.1, 0.25, 0.5, 1, 2, 3, 5, 7.5, 10, 15, 20, 30, 50, 75, 100, 150, 250, 500, 1000, 2500)
_BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128, 256)
STAGES = ("decode", "queue", "inference", "total")


class Metrics:
    """Counters and histograms the runtime, the HTTP routes and the Zenoh node update."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "nr3d_requests",
            "Inference requests by transport and outcome",
            ["transport", "outcome"],
            registry=r,
        )
        self.stage_ms = Histogram(
            "nr3d_stage_ms",
            "Per-request latency of each stage (ms)",
            ["stage"],
            buckets=_MS_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "nr3d_batch_size", "Requests fused into one onnxruntime run", buckets=_BATCH_BUCKETS, registry=r
        )
        self.batch_ms = Histogram(
            "nr3d_batch_run_ms", "Duration of one onnxruntime run (ms)", buckets=_MS_BUCKETS, registry=r
        )
        self.zenoh_messages = Counter(
            "nr3d_zenoh_messages", "Zenoh messages received, by key kind (act, frame)", ["kind"], registry=r
        )
        self.zenoh_errors = Counter(
            "nr3d_zenoh_errors", "Zenoh messages answered with an error, by error code", ["code"], registry=r
        )
        self.stale_dropped = Counter(
            "nr3d_stale_frames_dropped", "Frames dropped because they were older than the max age", registry=r
        )
        self.superseded = Counter(
            "nr3d_frames_superseded",
            "Frames replaced by a newer frame of the same robot before inference",
            registry=r,
        )
        self.model_loaded = Gauge("nr3d_model_loaded", "1 when the policy is loaded", registry=r)

    def observe_batch(self, size: int, run_ms: float) -> None:
        self.batch_size.observe(size)
        self.batch_ms.observe(run_ms)

    def observe_timing(self, timing_ms: dict[str, float]) -> None:
        for stage in STAGES:
            if stage in timing_ms:
                self.stage_ms.labels(stage).observe(timing_ms[stage])

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
