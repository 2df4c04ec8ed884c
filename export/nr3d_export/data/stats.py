"""Normalisation statistics of a dataset's state and action, in the form ``Nr3dPolicy(cfg, stats)`` takes.

numpy only (the torch side converts with ``nr3d_export.data.torch_dataset.stats_to_torch``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nr3d_export.data.lerobot import LeRobotDataset

# A dimension that never moves in the demonstrations (e.g. a locked wrist) would divide by zero in
# (x - mean) / std; flooring std keeps its normalised value at 0 without amplifying noise.
MIN_STD = 1e-4


def array_stats(x: np.ndarray, min_std: float = MIN_STD) -> dict[str, np.ndarray]:
    """mean / std / min / max over rows of ``x`` (N, D) as float32 (D,) arrays; std floored at ``min_std``."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"array_stats needs a non-empty (N, D) array, got shape {x.shape}")
    return {
        "mean": x.mean(0).astype(np.float32),
        "std": np.maximum(x.std(0), min_std).astype(np.float32),
        "min": x.min(0).astype(np.float32),
        "max": x.max(0).astype(np.float32),
    }


def compute_stats(
    ds: LeRobotDataset, episodes: Sequence[int] | None = None, min_std: float = MIN_STD
) -> dict[str, dict[str, np.ndarray]]:
    """{"state": {...}, "action": {...}} over the frames of ``episodes`` (all when None).

    Computed from the data files rather than meta/stats.json so that datasets written by other tools, and
    training subsets, get exact figures; for the whole dataset they agree with stats.json.
    """
    eps = range(ds.num_episodes) if episodes is None else episodes
    rows = np.concatenate([np.arange(ds.episodes[e].from_index, ds.episodes[e].to_index) for e in eps])
    out = {"action": array_stats(ds.action[rows], min_std)}
    if ds.state.shape[1]:
        out["state"] = array_stats(ds.state[rows], min_std)
    else:
        out["state"] = {k: np.zeros(0, np.float32) for k in ("mean", "std", "min", "max")}
    return out
