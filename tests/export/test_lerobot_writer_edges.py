"""LeRobotWriter edge cases: video sizes mp4v cannot hold, image statistics memory, failures while finalizing."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from nr3d_export.data.lerobot import LeRobotDataset, LeRobotWriter

from nr3d_serve.errors import ConfigError, DatasetError

NAMES = tuple(f"j{i}.pos" for i in range(6))


@pytest.mark.parametrize("size", [(63, 64), (64, 63), {"front": (64, 64), "side": (48, 49)}])
def test_video_sizes_that_yuv420p_cannot_hold_are_refused_before_recording(tmp_path, size):
    # OpenCV's mp4v writer silently crops odd sides (63x64 frames come back 62x64), so such a recording would
    # only fail when training decodes it
    cams = ["front"] if isinstance(size, tuple) else ["front", "side"]
    with pytest.raises(ConfigError, match="even"):
        LeRobotWriter(tmp_path / "ds", 30, "k", cams, size, NAMES, NAMES)
    assert list(tmp_path.iterdir()) == []
    # PNG frames have no such limit
    sizes = dict.fromkeys(cams, size) if isinstance(size, tuple) else size
    w = LeRobotWriter(tmp_path / "png", 30, "k", cams, size, NAMES, NAMES, video=False)
    w.add_frame({c: np.full((*sizes[c], 3), 7, np.uint8) for c in cams}, np.zeros(6), np.zeros(6), "t")
    w.save_episode()
    w.finalize()
    ds = LeRobotDataset(tmp_path / "png")
    assert all(ds.images(c).shape[1:3] == sizes[c] for c in cams)


def test_image_stats_are_exact_and_need_no_float_copy_of_the_episode(tmp_path):
    rng = np.random.default_rng(0)
    H, W, n = 120, 160, 40
    frames = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    frames[:, :, :, 2] //= 4  # channel 2 in [0, 63]
    w = LeRobotWriter(tmp_path / "ds", 30, "k", ["front"], (H, W), NAMES, NAMES)
    for f in frames:
        w.add_frame({"front": f}, np.zeros(6), np.zeros(6), "t")
    tracemalloc.start()
    try:
        w.save_episode()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    w.finalize()
    # the buffered episode is n*H*W*3 bytes; float64 copies of its pixels are 8x that each
    assert peak < 2 * frames.nbytes, f"save_episode peaked at {peak / frames.nbytes:.1f}x the episode's bytes"
    st = LeRobotDataset(tmp_path / "ds").stats_json()["observation.images.front"]
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0
    for k, v in (("mean", px.mean(0)), ("std", px.std(0)), ("min", px.min(0)), ("max", px.max(0))):
        np.testing.assert_allclose(np.array(st[k]).reshape(3), v, rtol=1e-9, atol=1e-12, err_msg=k)


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_finalize_that_fails_on_leaving_the_block_leaves_no_temp_directory(tmp_path, monkeypatch, error):
    def fail(self):
        raise error

    monkeypatch.setattr(LeRobotWriter, "_write_meta", fail)
    with (
        pytest.raises(DatasetError if isinstance(error, OSError) else KeyboardInterrupt),
        LeRobotWriter(tmp_path / "ds", 30, "k", ["front"], (32, 32), NAMES, NAMES) as w,
    ):
        w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.zeros(6), "t")
        w.save_episode()
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor the hidden .ds.partial-* directory
