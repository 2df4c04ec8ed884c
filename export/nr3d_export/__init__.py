"""nr3d_export: the torch side of nr3d — the NoReal3D policy, its trainer, and the ONNX exporter.

Attributes load lazily so that torch-free parts (the LeRobot dataset writer used by the simulator's recorder)
can be imported without torch installed.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> module that defines it (an explicit table, so readers and tools can follow it)
_LAZY: dict[str, str] = {
    "pseudo_point_map": "nr3d_export.model.pseudo_points",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'nr3d_export' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
