"""Closed-loop control benchmark: the served tiny policy drives the simulated arm at 30 Hz for ``--seconds``.

Starts ``uvicorn nr3d_serve.app:app`` as a subprocess (NR3D_MODEL = ``--model``, or a tiny export made in a
subprocess so this process never imports torch), Zenoh on a loopback port; then runs the chunk executor on a
``SimRobot`` (real-time MuJoCo, SimMotorBank on a python-can virtual bus, the real Bridge), asking the service
over Zenoh (``--transport http`` for HTTP). Prints ONE JSON object: ticks, missed_ticks, jitter_ms_p50/p99/max,
idle_ticks (ticks without a fresh action once running), chunk latency, sim_render_ms_p50, physics lag.

    python bench/control_loop.py [--seconds 60] [--model tiny.onnx] [--transport zenoh|http] [--merge weighted]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def export_tiny(out_dir: Path) -> Path:
    code = "import sys; from nr3d_export.onnx_export import export_tiny_for_tests as f; print(f(sys.argv[1]))"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code, str(out_dir)], capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"tiny export failed:\n{done.stderr[-2000:]}")
    return Path(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--model", type=Path, default=None, help="ONNX policy (default: a fresh tiny export)")
    p.add_argument("--transport", choices=("zenoh", "http"), default="zenoh")
    p.add_argument("--merge", choices=("latest", "weighted", "ensemble"), default="weighted")
    p.add_argument("--threshold", type=float, default=0.5)
    p.add_argument("--task", default="touch_cube")
    p.add_argument("--threads", type=int, default=1, help="service onnxruntime threads")
    p.add_argument("--rt-priority", type=int, default=20, help="SCHED_FIFO priority of the ticker; 0: normal")
    p.add_argument(
        "--gil-switch-ms", type=float, default=1.0, help="GIL switch interval while ticking; 0: leave"
    )
    args = p.parse_args(argv)

    from nr3d_clients.camera import robot_zenoh_config
    from nr3d_clients.executor import ChunkExecutor, ExecutorConfig
    from nr3d_clients.robot import SimRobot, SimRobotConfig
    from nr3d_clients.sim.tasks import episode_seed

    from nr3d_serve.errors import MotorError
    from nr3d_serve.process import ServiceProcess
    from nr3d_serve.remote import HttpPolicy, ZenohPolicy
    from nr3d_serve.zenoh_config import open_session

    tmp = Path(tempfile.mkdtemp(prefix="nr3d-bench-loop-"))
    model = args.model or export_tiny(tmp)
    svc = ServiceProcess(model, log_path=tmp / "service.log", threads=args.threads).start()
    session = robot = None
    try:
        if args.transport == "zenoh":
            session = open_session(robot_zenoh_config(svc.endpoint))
            policy = ZenohPolicy(session, "bench", timeout=1.0)
        else:
            policy = HttpPolicy(svc.url, timeout=1.0, robot_id="bench")
        robot = SimRobot(policy.spec, SimRobotConfig(task=args.task))
        robot.reset(seed=episode_seed("eval", 0))
        gil = args.gil_switch_ms / 1e3 if args.gil_switch_ms > 0 else None
        cfg = ExecutorConfig(
            merge=args.merge,
            request_threshold=args.threshold,
            gil_switch_interval_s=gil,
            rt_priority=args.rt_priority or None,
        )
        ex = ChunkExecutor(policy, robot.observe, robot.send_target, cfg, hold=robot.hold, on_tick=robot.tick)
        t0 = time.monotonic()
        fault = ""
        try:
            ex.run(duration_s=args.seconds)
        except MotorError as e:  # reported in the JSON, not a traceback
            fault = str(e)
        wall = time.monotonic() - t0
        stats = ex.stop()
        s = stats.summary()
        lag = robot.runner.max_lag_s
        robot.stop()
        render = np.asarray(robot.render_ms or [np.nan])
        out = {
            "seconds": round(wall, 2),
            "transport": args.transport,
            "merge": args.merge,
            "control_hz": cfg.control_hz,
            "gil_switch_ms": args.gil_switch_ms,
            "rt_priority": args.rt_priority,
            "chunk_size": policy.spec.chunk_size,
            "ticks": s["ticks"],
            "missed_ticks": s["missed_ticks"],
            "jitter_ms_p50": round(s["jitter_ms_p50"], 3),
            "jitter_ms_p99": round(s["jitter_ms_p99"], 3),
            "jitter_ms_max": round(s["jitter_ms_max"], 3),
            "tick_work_ms_p50": round(s["tick_work_ms_p50"], 3),
            "tick_work_ms_p99": round(s["tick_work_ms_p99"], 3),
            "idle_ticks": s["idle_ticks"],
            "hold_ticks_before_first_chunk": s["hold_ticks"] - s["idle_ticks"],
            "executed_ticks": s["executed_ticks"],
            "requests": s["requests"],
            "chunks": s["chunks"],
            "chunks_stale": s["chunks_stale"],
            "request_errors": s["request_errors"],
            "chunk_latency_ms_p50": round(s["chunk_latency_ms_p50"], 2),
            "chunk_latency_ms_p99": round(s["chunk_latency_ms_p99"], 2),
            "sim_render_ms_p50": round(float(np.nanpercentile(render, 50)), 3),
            "sim_render_ms_p99": round(float(np.nanpercentile(render, 99)), 3),
            "sim_max_lag_ms": round(lag * 1e3, 2),
            "bridge_mode": robot.bridge.mode,
        }
        if fault:
            out["fault"] = fault
        print(json.dumps(out))
        return 1 if fault else 0
    finally:
        if robot is not None:
            robot.close()
        if session is not None:
            session.close()
        svc.stop()


if __name__ == "__main__":
    raise SystemExit(main())
