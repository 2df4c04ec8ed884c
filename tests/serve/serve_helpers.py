"""Helpers of the service tests: a real uvicorn subprocess on free loopback ports, Prometheus text parsing."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import urllib.error
import urllib.request
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from nr3d_serve.process import ServiceProcess

REPO = Path(__file__).resolve().parents[2]


class Server(ServiceProcess):
    """The service tests' server: launched at once (``wait_ready`` waits); ``zenoh`` is its listening endpoint."""

    def __init__(self, env: dict[str, str], log_path: Path) -> None:
        super().__init__(log_path=log_path, env=env, log_level="info")
        self.launch()

    @property
    def port(self) -> int:
        return self.http_port

    @property
    def zenoh(self) -> str:
        return self.endpoint

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def metrics(self) -> str:
        return self.get_text("/metrics")


@contextmanager
def running_server(env: dict[str, str], log_path: Path) -> Iterator[Server]:
    srv = Server(env, log_path)
    try:
        yield srv.wait_ready()
    finally:
        srv.stop()


def run_bench(script: str, *args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    """``python bench/<script> ARGS`` from the repository root, output captured as text."""
    return subprocess.run(
        [sys.executable, str(REPO / "bench" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def metric_value(text: str, name: str, **labels: str) -> float:
    """The value of one sample in a Prometheus text exposition (0 when absent)."""
    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    for line in text.splitlines():
        if line.startswith("#"):
            continue
        key, _, val = line.rpartition(" ")
        if "{" in key:
            n, rest = key.split("{", 1)
            got = ",".join(sorted(rest.rstrip("}").split(",")))
        else:
            n, got = key, ""
        if n == name and got == want:
            return float(val)
    return 0.0


def load_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def png_claiming(width: int, height: int) -> bytes:
    """A tiny PNG whose IHDR claims width x height (a decompression bomb's header)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (
        b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk)) + b"IEND"
    )
