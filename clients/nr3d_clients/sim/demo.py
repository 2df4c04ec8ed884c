"""``nr3d-sim demo``: the quickstart — the service with its bundled default policy drives the simulated arm.

    nr3d-sim demo [--episodes 3] [--task touch_cube] [--model FILE.onnx] [--time-limit S]

Starts ``uvicorn nr3d_serve.app:app`` as a subprocess on a free loopback port, with Zenoh listening on another
free loopback port and no other configuration (every ``NR3D_*`` variable of the caller's environment is left
out, so the service loads its bundled ``nr3d_serve/models/default.onnx`` unless ``--model`` names a file),
waits for ``/readyz``, then runs ``nr3d-sim eval``'s closed loop over Zenoh: the sim cameras -> frames ->
the service -> chunks -> executor -> Bridge -> python-can virtual bus -> simulated motors -> MuJoCo, in real
time, at the eval split's (unseen) positions. Prints one line per episode and a final JSON object, then stops
the service. Robot side: this module starts the service as a process; it imports neither torch nor onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nr3d_serve.errors import ConfigError
from nr3d_serve.process import ServiceProcess

ROBOT_ID = "sim"


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs; ``model`` None: the service's bundled default policy."""

    task: str = "touch_cube"
    episodes: int = 3
    seed: int = 0
    model: Path | None = None
    time_limit_s: float | None = None  # None: the task's own limit
    ready_timeout_s: float = 90.0
    threads: int = 1  # onnxruntime threads of the service (NR3D_THREADS)

    def __post_init__(self) -> None:
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise ConfigError(f"demo: episodes must be an integer >= 1, got {self.episodes!r}")
        if self.model is not None and not Path(self.model).is_file():
            raise ConfigError(f"demo: --model {str(self.model)!r} is not a file (an exported .onnx policy)")
        if self.time_limit_s is not None and not (math.isfinite(self.time_limit_s) and self.time_limit_s > 0):
            raise ConfigError(f"demo: time limit must be > 0 seconds, got {self.time_limit_s!r}")


def run_demo(cfg: DemoConfig, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Start the service, run ``cfg.episodes`` closed-loop episodes over Zenoh, stop it; the summary dict."""
    from nr3d_clients.sim.evaluate import EvalConfig

    ecfg = EvalConfig(task=cfg.task, episodes=cfg.episodes, seed=cfg.seed, time_limit_s=cfg.time_limit_s)
    t0 = time.monotonic()
    # Only what the demo needs: an operator's NR3D_* settings (another model, a token, robots) stay out.
    with tempfile.TemporaryDirectory(prefix="nr3d-demo-") as tmp:
        svc = ServiceProcess(
            cfg.model,
            log_path=Path(tmp) / "service.log",
            threads=cfg.threads,
            clean_env=True,
            env={"NR3D_INSTANCE": f"demo-{os.getpid()}"},
        )
        try:
            svc.start(cfg.ready_timeout_s)
            summary = _episodes(svc, ecfg, say, t0)
        finally:
            svc.stop()
    summary.update(
        served_model=str(cfg.model) if cfg.model is not None else "default",
        transport="zenoh",
        wall_s=round(time.monotonic() - t0, 1),
    )
    return summary


def _episodes(svc: ServiceProcess, ecfg: Any, say: Callable[[str], None], t0: float) -> dict[str, Any]:
    """The closed-loop episodes against a ready service, over Zenoh."""
    from nr3d_clients.sim.evaluate import evaluate, remote_policy

    info = svc.get_json("/v1/policy")
    say(
        f"service ready at {svc.url} (zenoh {svc.endpoint}) in {time.monotonic() - t0:.1f} s: "
        f"model {info['model_id']!r}, cameras {[c['name'] for c in info['cameras']]}"
    )
    conn = argparse.Namespace(zenoh=svc.endpoint, http=None, robot_id=ROBOT_ID, timeout=2.0, token=None)
    policy, close = remote_policy(conn)
    try:
        return evaluate(policy, ecfg, on_episode=say)
    finally:
        close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``demo`` subcommand's options."""
    p.add_argument("--task", default="touch_cube", help="task name (touch_cube, stack_cube, place_in_bin)")
    p.add_argument("--episodes", type=int, default=3, help="closed-loop episodes to run")
    p.add_argument("--seed", type=int, default=0, help="first evaluation seed (eval split)")
    p.add_argument("--model", type=Path, default=None, help="serve this .onnx instead of the bundled default")
    p.add_argument("--time-limit", type=float, default=None, help="seconds per episode (default: the task's)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads of the service")


def run_cli(args: argparse.Namespace) -> int:
    """``nr3d-sim demo``: exit 0 after the episodes (whatever their outcome), 2 on a configuration error."""
    from nr3d_clients.sim.tasks import get_task

    cfg = DemoConfig(
        task=args.task,
        episodes=args.episodes,
        seed=args.seed,
        model=args.model,
        time_limit_s=args.time_limit,
        threads=args.threads,
    )
    get_task(cfg.task)  # an unknown task fails before the service starts
    summary = run_demo(cfg, say=lambda line: print(line, flush=True))
    print(json.dumps(summary), flush=True)
    return 0


__all__ = ["DemoConfig", "add_arguments", "run_cli", "run_demo"]
