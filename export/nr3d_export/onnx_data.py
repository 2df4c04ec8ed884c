"""Real observations for the exporter (parity on real frames, int8 calibration) from a LeRobot v3 dataset.

Frames are taken evenly spread over the whole dataset, images resized to the model's input size and the intrinsics
scaled with them (``nr3d_serve.spec.scale_intrinsics``), exactly what a robot would send after the same resize.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nr3d_serve.errors import DatasetError
from nr3d_serve.spec import PolicySpec, intrinsics_from_fov, scale_intrinsics

from .data.lerobot import LeRobotDataset

DEFAULT_FOV_DEG = 60.0  # only for datasets without intrinsics feeding explicit-intrinsics models


def dataset_observations(
    root: str | Path, spec: PolicySpec, n: int, fov_deg: float | None = None
) -> dict[str, np.ndarray]:
    """``n`` observations: images uint8 (n, N_cam, H, W, 3), intrinsics float32 (n, N_cam, 3, 3), state (n, S)."""
    ds = LeRobotDataset(root)
    missing = [c for c in spec.camera_names if c not in ds.cameras]
    if missing:
        raise DatasetError(
            f"dataset {str(root)!r} has cameras {list(ds.cameras)}; the policy needs {list(spec.camera_names)}"
            f" (missing {missing})"
        )
    if spec.state_dim and tuple(ds.state_names) != tuple(spec.state_names):
        raise DatasetError(
            f"dataset {str(root)!r} has state {list(ds.state_names)}; the policy reads {list(spec.state_names)}"
        )
    if ds.num_frames == 0:
        raise DatasetError(f"dataset {str(root)!r} has no frames")
    idx = np.unique(np.linspace(0, ds.num_frames - 1, min(n, ds.num_frames)).round().astype(int))
    h, w = spec.cameras[0].height, spec.cameras[0].width
    k_all = ds.intrinsics
    images, intr = [], []
    for c in spec.camera_names:
        images.append(ds.frames_at(c, idx, (h, w)))  # (n, H, W, 3): only those frames are decoded
        sh, sw = ds.image_sizes[c]
        k = k_all[c] if k_all is not None else intrinsics_from_fov(sh, sw, fov_deg or DEFAULT_FOV_DEG)
        intr.append(np.broadcast_to(scale_intrinsics(k, w / sw, h / sh), (len(idx), 3, 3)))
    out = {
        "images": np.ascontiguousarray(np.stack(images, axis=1)),  # (n, N_cam, H, W, 3)
        "intrinsics": np.ascontiguousarray(np.stack(intr, axis=1), dtype=np.float32),  # (n, N_cam, 3, 3)
    }
    if spec.state_dim:
        out["state"] = np.ascontiguousarray(ds.state[idx], dtype=np.float32)  # (n, S)
    return out
