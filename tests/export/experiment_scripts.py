"""The scripts under experiments/ (files, not a package), loaded and run the way their users do."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[2]


def load(name: str) -> ModuleType:
    """experiments/<name>.py imported as a module."""
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run(name: str, *args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    """``python experiments/<name>.py ARGS`` from the repository root, output captured."""
    return subprocess.run(
        [sys.executable, str(REPO / "experiments" / f"{name}.py"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )
