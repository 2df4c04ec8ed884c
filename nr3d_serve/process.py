"""The service as a child process on loopback: ``uvicorn nr3d_serve.app:app`` with HTTP and Zenoh on free ports.

Used by ``nr3d-sim demo``, the benchmarks and the tests. The ports are fixed when the object is made, so a killed
service can be started again at the same endpoints (robots reconnect to it). Imports neither onnxruntime nor
torch: the child process does the heavy lifting.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from nr3d_serve.errors import TransportError


def free_port() -> int:
    """A TCP port free on the loopback interface right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``uvicorn nr3d_serve.app:app`` on 127.0.0.1: HTTP at ``url``, Zenoh listening on ``endpoint`` (peer mode).

    ``model`` None serves what the settings pick (``NR3D_MODEL`` in ``env``, else the bundled default).
    ``clean_env`` drops the caller's own ``NR3D_*`` variables first, so an operator's settings stay out.
    ``uvicorn_args`` are added to the command line (e.g. ``["--no-access-log"]``).
    """

    def __init__(
        self,
        model: str | os.PathLike[str] | None = None,
        *,
        log_path: str | os.PathLike[str],
        env: Mapping[str, str] | None = None,
        threads: int = 1,
        clean_env: bool = False,
        log_level: str = "warning",
        uvicorn_args: Sequence[str] = (),
    ) -> None:
        self._pick_ports()
        self.log_path = Path(log_path)
        base = {k: v for k, v in os.environ.items() if not (clean_env and k.startswith("NR3D_"))}
        base.update(
            NR3D_ZENOH_MODE="peer",
            NR3D_ZENOH_LISTEN=self.endpoint,
            NR3D_THREADS=str(threads),
            OMP_NUM_THREADS="1",
        )
        if model is not None:
            base["NR3D_MODEL"] = str(Path(model).resolve())
        base.update(env or {})
        self.env = base
        self.log_level = log_level
        self.uvicorn_args = list(uvicorn_args)
        self.proc: subprocess.Popen[bytes] | None = None
        self._was_ready = False
        self._log_mark = 0

    def _pick_ports(self) -> None:
        self.http_port, self.zenoh_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self, timeout_s: float = 90.0, port_tries: int = 3) -> ServiceProcess:
        """Start the process (appending to the log) and wait until ``/readyz`` answers 200 (``wait_ready``)."""
        self.launch()
        return self.wait_ready(timeout_s, port_tries)

    def launch(self) -> None:
        """Start the process without waiting for it (``wait_ready`` waits)."""
        cmd = [sys.executable, "-m", "uvicorn", "nr3d_serve.app:app", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.http_port), "--log-level", self.log_level, *self.uvicorn_args]
        self._log_mark = self.log_path.stat().st_size if self.log_path.exists() else 0
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout_s: float = 90.0, port_tries: int = 3) -> ServiceProcess:
        """Wait until ``/readyz`` answers 200; a process that exits first, or a timeout, raises TransportError.

        A free port can be taken by another process between ``free_port()`` and the service's bind. Until the
        service has been ready once, a launch that fails on "address already in use" picks new ports (``url``
        and ``endpoint`` change) and launches again, ``port_tries`` launches in all; a restart keeps its ports.
        """
        tries = max(1, port_tries)
        for attempt in range(tries):
            try:
                self._wait_once(timeout_s)
            except TransportError:
                in_use = "address already in use" in self.log_tail(since=self._log_mark).lower()
                if self._was_ready or not in_use or attempt == tries - 1:
                    raise
                old = self.endpoint
                self._pick_ports()
                if self.env.get("NR3D_ZENOH_LISTEN") == old:
                    self.env["NR3D_ZENOH_LISTEN"] = self.endpoint
                self.launch()
                continue
            self._was_ready = True
            return self
        raise AssertionError("unreachable")

    def _wait_once(self, timeout_s: float) -> None:
        assert self.proc is not None, "launch() first"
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
                pass  # not listening yet
            time.sleep(0.1)
        self.stop()
        raise TransportError(f"the service was not ready within {timeout_s} s:\n{self.log_tail()}")

    def get_json(self, path: str) -> Any:
        with urllib.request.urlopen(self.url + path, timeout=5.0) as r:
            return json.loads(r.read())

    def get_text(self, path: str) -> str:
        with urllib.request.urlopen(self.url + path, timeout=5.0) as r:
            return r.read().decode()

    def log_tail(self, chars: int = 3000, since: int = 0) -> str:
        """The end of the log (from byte ``since`` on)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(since)
                return f.read().decode(errors="replace")[-chars:]
        except OSError:
            return ""

    def kill(self) -> None:
        """SIGKILL: a crash, not a graceful shutdown."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """SIGTERM (uvicorn's graceful shutdown), SIGKILL after ``timeout_s``; returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


__all__ = ["ServiceProcess", "free_port"]
