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
    # config (torch-free)
    "PolicyConfig": "nr3d_export.config",
    "TrainConfig": "nr3d_export.config",
    "Nr3dConfig": "nr3d_export.config",
    "PRESETS": "nr3d_export.config",
    "get_config": "nr3d_export.config",
    "config_to_dict": "nr3d_export.config",
    "config_from_dict": "nr3d_export.config",
    # model (torch)
    "pseudo_point_map": "nr3d_export.model.pseudo_points",
    "Nr3dPolicy": "nr3d_export.model.policy",
    "build_policy": "nr3d_export.model.policy",
    "TorchPolicy": "nr3d_export.model.torch_policy",
    "ssi_loss": "nr3d_export.depth_pretrain",
    "pretrain_depth": "nr3d_export.depth_pretrain",
    # checkpoints (torch)
    "CHECKPOINT_FORMAT_VERSION": "nr3d_export.checkpoint",
    "save_checkpoint": "nr3d_export.checkpoint",
    "load_checkpoint": "nr3d_export.checkpoint",
    "LoadedCheckpoint": "nr3d_export.checkpoint",
    # ONNX export (torch, onnx)
    "export_checkpoint": "nr3d_export.onnx_export",
    "export_policy": "nr3d_export.onnx_export",
    "ExportOptions": "nr3d_export.onnx_export",
    "read_spec": "nr3d_export.onnx_export",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'nr3d_export' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
