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
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nr3d_serve.errors import ConfigError, TransportError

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


def free_port() -> int:
    """A TCP port free on the loopback interface right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``uvicorn nr3d_serve.app:app`` on loopback: HTTP on ``url``, Zenoh listening on ``endpoint``."""

    def __init__(self, model: Path | None = None, threads: int = 1, log_dir: Path | None = None) -> None:
        self.http_port, self.zenoh_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self._tmp = None if log_dir is not None else tempfile.TemporaryDirectory(prefix="nr3d-demo-")
        self.log_path = Path(log_dir if log_dir is not None else self._tmp.name) / "service.log"
        # Only what the demo needs: an operator's NR3D_* settings (another model, a token, robots) stay out.
        env = {k: v for k, v in os.environ.items() if not k.startswith("NR3D_")}
        env.update(
            NR3D_ZENOH_MODE="peer",
            NR3D_ZENOH_LISTEN=self.endpoint,
            NR3D_THREADS=str(threads),
            NR3D_INSTANCE=f"demo-{os.getpid()}",
        )
        if model is not None:
            env["NR3D_MODEL"] = str(Path(model).resolve())
        self._env = env
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 90.0) -> None:
        """Start the process and wait until ``/readyz`` answers 200 (model loaded, Zenoh up)."""
        cmd = [sys.executable, "-m", "uvicorn", "nr3d_serve.app:app", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.http_port), "--log-level", "warning"]
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(cmd, env=self._env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise TransportError(
                    f"the service exited with code {self.proc.returncode} before it was ready:\n{self.log_tail()}"
                )
            try:
                with urllib.request.urlopen(self.url + "/readyz", timeout=2.0) as r:
                    if r.status == 200:
                        return
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.1)
        self.stop()
        raise TransportError(f"the service was not ready within {timeout_s} s:\n{self.log_tail()}")

    def policy_info(self) -> dict[str, Any]:
        """``GET /v1/policy``: what the service serves (model_id, cameras, chunk, ...)."""
        with urllib.request.urlopen(self.url + "/v1/policy", timeout=5.0) as r:
            return json.loads(r.read())

    def log_tail(self, chars: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """SIGTERM (uvicorn's graceful shutdown), SIGKILL after ``timeout_s``; returns the exit code."""
        rc = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            rc = self.proc.returncode
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        return rc

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_demo(cfg: DemoConfig, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Start the service, run ``cfg.episodes`` closed-loop episodes over Zenoh, stop it; the summary dict."""
    from nr3d_clients.sim.evaluate import EvalConfig, evaluate, remote_policy

    ecfg = EvalConfig(task=cfg.task, episodes=cfg.episodes, seed=cfg.seed, time_limit_s=cfg.time_limit_s)
    t0 = time.monotonic()
    with ServiceProcess(cfg.model, cfg.threads) as svc:
        svc.start(cfg.ready_timeout_s)
        info = svc.policy_info()
        say(
            f"service ready at {svc.url} (zenoh {svc.endpoint}) in {time.monotonic() - t0:.1f} s: "
            f"model {info['model_id']!r}, cameras {[c['name'] for c in info['cameras']]}"
        )
        conn = argparse.Namespace(zenoh=svc.endpoint, http=None, robot_id=ROBOT_ID, timeout=2.0, token=None)
        policy, close = remote_policy(conn)
        try:
            summary = evaluate(policy, ecfg, on_episode=say)
        finally:
            close()
    summary.update(
        served_model=str(cfg.model) if cfg.model is not None else "default",
        transport="zenoh",
        wall_s=round(time.monotonic() - t0, 1),
    )
    return summary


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


__all__ = ["DemoConfig", "ServiceProcess", "add_arguments", "free_port", "run_cli", "run_demo"]
