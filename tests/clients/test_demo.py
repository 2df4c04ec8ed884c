"""``nr3d-sim demo``: the quickstart starts the service with its bundled default policy, drives the simulated arm
over Zenoh, prints the episodes and a final JSON, and stops the service. Real parts: uvicorn subprocess, Zenoh on
loopback, MuJoCo, the Bridge on a python-can virtual bus."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mujoco")

REPO = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = REPO / "nr3d_serve" / "models" / "default.onnx"


def _demo(*args: str, timeout: float = 150.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NR3D_MODEL": "/nonexistent/must-be-ignored.onnx"}
    return subprocess.run(
        [sys.executable, "-m", "nr3d_clients.sim.cli", "demo", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the bundled default policy is not built")
def test_demo_runs_one_episode_with_the_default_policy_and_stops_the_service() -> None:
    done = _demo("--episodes", "1", "--time-limit", "2.5")
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    ready = next(ln for ln in lines if ln.startswith("service ready at "))
    url = ready.split()[3]
    episode = next(ln for ln in lines if ln.startswith("episode 1/1 seed 1000000: "))
    assert episode.split(": ")[1].split()[0] in ("success", "failure")
    figures = dict(kv.split("=", 1) for kv in episode.split(": ", 1)[1].split()[1:] if "=" in kv)
    # the service's chunks drove the arm: chunks arrived, no request failed
    assert int(figures["chunks"]) >= 1 and int(figures["request_errors"]) == 0 and int(figures["ticks"]) > 30
    summary = json.loads(lines[-1])
    assert summary["episodes"] == 1 and summary["successes"] in (0, 1)
    assert summary["served_model"] == "default" and summary["transport"] == "zenoh"
    assert f"model {summary['model_id']!r}" in ready  # the caller's NR3D_MODEL was not used
    # the service is gone once the demo returns
    host, port = url.removeprefix("http://").split(":")
    with socket.socket() as s:
        assert s.connect_ex((host, int(port))) != 0


def test_demo_refuses_a_missing_model_file_before_starting_anything(tmp_path: Path) -> None:
    missing = tmp_path / "nope.onnx"
    done = _demo("--model", str(missing), timeout=60)
    assert done.returncode == 2
    assert str(missing) in done.stderr and "not a file" in done.stderr
    assert "service ready" not in done.stdout
