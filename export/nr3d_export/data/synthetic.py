"""A small synthetic LeRobot v3 dataset whose actions can only be read from the images.

Each episode shows a coloured square moving across a grey background (a bouncing path, different per episode);
the front camera sees its (x, y), the side camera sees (x, y) mirrored. The actions are joint-space targets computed
from the square's position, so a policy must look at the images to predict them; the state is an unrelated smooth
random walk (a policy cannot shortcut through it). Used by the tests, the training benchmark and quick demos.
torch-free (numpy + the writer).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nr3d_export.data.lerobot import LeRobotWriter
from nr3d_serve.spec import KOCH_JOINTS, intrinsics_from_fov

# The Koch arm's joint names as LeRobot writes them (same as nr3d_export.config.KOCH_NAMES).
KOCH_NAMES = tuple(f"{j}.pos" for j in KOCH_JOINTS)


def square_actions(x: float, y: float) -> np.ndarray:
    """Joint targets (radians-like) for a square centred at normalised image position (x, y) in [0, 1]."""
    return np.array(
        [x - 0.5, y - 0.5, x + y - 1.0, x - y, 0.5 * x, 1.0 if x > 0.5 else 0.0], dtype=np.float32
    )


def write_synthetic_dataset(
    root: str | os.PathLike[str],
    *,
    episodes: int = 2,
    frames: int = 20,
    cameras: Sequence[str] = ("front", "side"),
    image_size: tuple[int, int] = (64, 64),
    fps: float = 30.0,
    fov_deg: float | None = 60.0,
    video: bool = True,
    depth: bool = False,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Write the dataset to ``root``; ``fov_deg=None`` stores no intrinsics (like a dataset from elsewhere)."""
    rng = np.random.default_rng(seed)
    H, W = image_size
    side = max(4, min(H, W) // 6)
    intr = None if fov_deg is None else {c: intrinsics_from_fov(H, W, fov_deg) for c in cameras}
    colours = np.array([[230, 40, 40], [40, 200, 60], [50, 80, 230], [230, 200, 40]], dtype=np.uint8)
    writer = LeRobotWriter(
        root,
        fps,
        "koch_synthetic",
        cameras,
        image_size,
        KOCH_NAMES,
        KOCH_NAMES,
        intr,
        video=video,
        depth_cameras=tuple(cameras) if depth else (),
        overwrite=overwrite,
    )
    with writer:
        for e in range(episodes):
            pos = rng.uniform(0.15, 0.85, size=2)
            vel = rng.uniform(-0.04, 0.04, size=2)
            state = rng.normal(0.0, 0.1, size=6)
            colour = colours[e % len(colours)]
            for _ in range(frames):
                x, y = pos
                imgs = {}
                for i, c in enumerate(cameras):
                    img = np.full((H, W, 3), 90, dtype=np.uint8)
                    cx, cy = (x, y) if i % 2 == 0 else (1.0 - x, y)  # the side camera sees it mirrored
                    u0 = round(cx * (W - side))
                    v0 = round(cy * (H - side))
                    img[v0 : v0 + side, u0 : u0 + side] = colour
                    imgs[c] = img
                d = None
                if depth:
                    d = {c: np.full((H, W), 1.0, np.float32) for c in cameras}
                    for c in cameras:
                        d[c][imgs[c][..., 0] != 90] = 0.6  # the square floats in front of the background
                writer.add_frame(imgs, state, square_actions(x, y), "follow the square", depth=d)
                state = 0.9 * state + rng.normal(0.0, 0.02, size=6)
                pos = pos + vel
                for k in range(2):  # bounce off the borders
                    if not 0.1 <= pos[k] <= 0.9:
                        vel[k] = -vel[k]
                        pos[k] = np.clip(pos[k], 0.1, 0.9)
            writer.save_episode()
    return Path(root)
