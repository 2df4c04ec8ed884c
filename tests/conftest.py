"""Shared test set-up: offscreen MuJoCo, no user CAN config, few threads (CI has two cores)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "2")


# --- exported tiny policies (nr3d-export), for the service and client tests --------------------------------------
import subprocess
import sys
from pathlib import Path

import pytest


def _export_tiny(out_dir: Path, head: str) -> Path:
    """Export a tiny untrained policy in a subprocess, so torch is never imported into the test process (the
    service's tests check that it runs without torch)."""
    code = (
        "import sys; from nr3d_export.onnx_export import export_tiny_for_tests as f;"
        f" print(f(sys.argv[1], head={head!r}, seed=0))"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code, str(out_dir)], capture_output=True, text=True, timeout=300, env=env
    )
    if done.returncode != 0:
        raise RuntimeError(f"exporting the tiny {head} policy failed:\n{done.stderr[-3000:]}")
    return Path(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="session")
def tiny_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny untrained ACT policy (explicit intrinsics, 2 cameras 96x128, 6 state, 6 actions, chunk 20) exported
    by nr3d-export: the contract's inputs images/intrinsics/state -> actions, with nr3d.spec metadata."""
    return _export_tiny(tmp_path_factory.mktemp("tiny_onnx"), "act")


@pytest.fixture(scope="session")
def tiny_onnx_diffusion(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Like ``tiny_onnx`` with a diffusion head: the graph also takes ``noise`` (B, 16, 6) and runs 8 DDIM steps
    in an ONNX Loop."""
    return _export_tiny(tmp_path_factory.mktemp("tiny_onnx_diffusion"), "diffusion")
