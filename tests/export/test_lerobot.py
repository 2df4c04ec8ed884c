"""LeRobot v3 writer -> reader round trip, metadata, statistics, and clear errors for broken datasets."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from nr3d_export.data.lerobot import LeRobotDataset, LeRobotWriter
from nr3d_export.data.stats import MIN_STD, array_stats, compute_stats
from nr3d_export.data.synthetic import write_synthetic_dataset

from nr3d_serve.errors import ConfigError, DatasetError
from nr3d_serve.spec import intrinsics_from_fov

NAMES = tuple(f"j{i}.pos" for i in range(6))


def _record(root, *, video=True, lengths=(20, 17), size=(64, 64), seed=0):
    """Two episodes, two cameras; returns what was written so the test can compare."""
    rng = np.random.default_rng(seed)
    H, W = size
    k = {"front": intrinsics_from_fov(H, W, 60.0), "side": intrinsics_from_fov(H, W, 45.0)}
    written = {"front": [], "side": [], "state": [], "action": [], "task": []}
    kinds = ("continuous",) * 5 + ("binary",)
    w = LeRobotWriter(
        root, 30, "koch", ["front", "side"], size, NAMES, NAMES, k, video=video, action_kinds=kinds
    )
    for e, n in enumerate(lengths):
        for t in range(n):
            imgs = {}
            for c, base in (("front", 40), ("side", 160)):
                img = np.full((H, W, 3), base, np.uint8)
                img[10 + t : 26 + t, 8 + 2 * e : 24 + 2 * e] = (220, 30, 30)  # a moving red block
                imgs[c] = img
                written[c].append(img)
            s, a = rng.normal(size=6), rng.normal(size=6)
            task = "pick" if e == 0 else "place"
            w.add_frame(imgs, s, a, task)
            written["state"].append(s)
            written["action"].append(a)
            written["task"].append(task)
        w.save_episode()
    w.finalize()
    return k, written


@pytest.mark.parametrize("video", [True, False])
def test_round_trip(tmp_path, video):
    root = tmp_path / "ds"
    k, written = _record(root, video=video)
    ds = LeRobotDataset(root)
    assert ds.cameras == ("front", "side")
    assert ds.image_sizes == {"front": (64, 64), "side": (64, 64)}
    assert ds.state_names == NAMES and ds.action_names == NAMES
    assert ds.action_kinds == ("continuous",) * 5 + ("binary",)
    assert ds.fps == 30.0 and ds.num_frames == 37 and ds.num_episodes == 2
    assert [(e.from_index, e.to_index, e.length) for e in ds.episodes] == [(0, 20, 20), (20, 37, 17)]
    assert ds.episodes[1].tasks == ("place",)
    np.testing.assert_allclose(ds.intrinsics["side"], k["side"], rtol=1e-6)
    np.testing.assert_allclose(ds.state, np.array(written["state"], np.float32))
    np.testing.assert_allclose(ds.action, np.array(written["action"], np.float32))
    assert list(ds.frame_index[18:22]) == [18, 19, 0, 1]
    assert list(ds.episode_index[18:22]) == [0, 0, 1, 1]
    # seconds since the episode's start, at 30 fps
    np.testing.assert_allclose(ds.timestamp[18:22], [18 / 30, 19 / 30, 0.0, 1 / 30], rtol=1e-6)
    with pytest.raises(IndexError, match=r"frame -1 out of range \[0, 37\)"):
        ds.frame(-1)  # not the last frame by Python's negative indexing
    f = ds.frame(25)
    assert f["task"] == "place" and f["episode_index"] == 1 and f["frame_index"] == 5
    for cam in ("front", "side"):
        got = ds.images(cam).astype(np.int16)
        ref = np.array(written[cam], np.int16)
        assert got.shape == (37, 64, 64, 3)
        err = np.abs(got - ref)
        if video:  # mp4v is lossy (colour shift of a few levels, soft edges), but every frame is in place
            assert err.mean() < 6.0, err.mean()
            for i in (0, 19, 20, 36):
                red = np.argwhere((got[i, ..., 0] > 150) & (got[i, ..., 1] < 100))
                ref_red = np.argwhere((ref[i, ..., 0] > 150) & (ref[i, ..., 1] < 100))
                np.testing.assert_allclose(red.mean(0), ref_red.mean(0), atol=1.0)
        else:  # PNG frames are exact
            assert err.max() == 0
    small = ds.images("front", (32, 48))
    assert small.shape == (37, 32, 48, 3) and small.dtype == np.uint8
    ep = ds.episode(1)
    assert ep["images"]["side"].shape == (17, 64, 64, 3) and ep["action"].shape == (17, 6)


def test_metadata_and_stats(tmp_path):
    root = tmp_path / "ds"
    _, written = _record(root)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 2 and info["total_frames"] == 37 and info["total_tasks"] == 2
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    assert info["features"]["observation.images.front"]["shape"] == [64, 64, 3]
    assert info["features"]["action"]["names"] == list(NAMES)
    assert (root / "videos/observation.images.side/chunk-000/file-000.mp4").is_file()
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps[1]["videos/observation.images.front/from_timestamp"] == pytest.approx(20 / 30)
    assert eps[1]["videos/observation.images.front/to_timestamp"] == pytest.approx(37 / 30)
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pylist()
    assert tasks == [{"task_index": 0, "task": "pick"}, {"task_index": 1, "task": "place"}]

    stats_file = json.loads((root / "meta/stats.json").read_text())
    a = np.array(written["action"], np.float64)
    np.testing.assert_allclose(stats_file["action"]["mean"], a.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats_file["action"]["std"], a.std(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats_file["action"]["min"], a.min(0), rtol=1e-6)
    np.testing.assert_allclose(
        stats_file["observation.state"]["max"], np.array(written["state"]).max(0), rtol=1e-6
    )
    assert stats_file["action"]["count"] == [37]
    img_mean = np.array(stats_file["observation.images.front"]["mean"])
    assert img_mean.shape == (3, 1, 1) and 0.0 < img_mean.min() < img_mean.max() < 1.0

    ds = LeRobotDataset(root)
    st = compute_stats(ds)
    np.testing.assert_allclose(st["action"]["mean"], a.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["state"]["max"], np.array(written["state"]).max(0), rtol=1e-6)
    only_first = compute_stats(ds, episodes=[0])
    np.testing.assert_allclose(only_first["action"]["min"], a[:20].min(0), rtol=1e-6)
    # a joint that never moves (a locked wrist) gets the floor std, not 0 to divide by
    locked = array_stats(np.column_stack([np.full(5, 0.3), np.arange(5.0)]))
    assert locked["std"][0] == np.float32(MIN_STD) and locked["std"][1] == pytest.approx(np.arange(5.0).std())


def test_an_overwrite_that_fails_to_move_in_keeps_the_old_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """finalize(overwrite=True) sets the old dataset aside, then moves the new one in; if that second move fails
    (a full or read-only disk, a Ctrl-C in between), the old one goes back: the path never ends up empty."""
    import nr3d_export.data.lerobot as lerobot

    root = tmp_path / "ds"

    def write(action: float, overwrite: bool) -> LeRobotWriter:
        w = LeRobotWriter(root, 30, "koch", ["front"], (32, 32), NAMES, NAMES, overwrite=overwrite)
        w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.full(6, action), "t")
        w.save_episode()
        return w

    write(1.0, False).finalize()
    w = write(2.0, True)
    real = os.replace

    def failing(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        if Path(dst) == root and ".old-" not in str(src):
            raise OSError(28, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(lerobot.os, "replace", failing)
    with pytest.raises(DatasetError, match=r"could not move the new dataset into place.*still holds the old"):
        w.finalize()
    monkeypatch.setattr(lerobot.os, "replace", real)
    np.testing.assert_array_equal(LeRobotDataset(root).action, np.ones((1, 6), np.float32))
    w.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temp or set-aside copy left


def test_writer_is_atomic_and_validates(tmp_path):
    root = tmp_path / "ds"
    with (
        pytest.raises(RuntimeError, match="crash"),
        LeRobotWriter(root, 30, "koch", ["front"], (32, 32), NAMES, NAMES) as w,
    ):
        w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.zeros(6), "t")
        w.save_episode()
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []  # no dataset, no temp directory left behind

    w = LeRobotWriter(root, 30, "koch", ["front"], (32, 32), NAMES, NAMES)
    with pytest.raises(DatasetError, match=r"camera 'front' image is uint8 \(32, 31, 3\)"):
        w.add_frame({"front": np.zeros((32, 31, 3), np.uint8)}, np.zeros(6), np.zeros(6), "t")
    with pytest.raises(DatasetError, match="no image for camera 'front'"):
        w.add_frame({"back": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.zeros(6), "t")
    with pytest.raises(DatasetError, match=r"action .*nan.* must be 6 finite numbers"):
        w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), [0, 0, 0, 0, 0, np.nan], "t")
    with pytest.raises(DatasetError, match=r"state .*inf.* must be 6 finite numbers"):
        w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, [0, 0, np.inf, 0, 0, 0], np.zeros(6), "t")
    with pytest.raises(DatasetError, match="no episodes"):
        w.finalize()
    w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.zeros(6), "t")
    w.discard_episode()  # a failed demonstration is dropped, not saved
    w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.ones(6), "t")
    w.save_episode()
    w.add_frame({"front": np.zeros((32, 32, 3), np.uint8)}, np.zeros(6), np.ones(6), "t")
    with pytest.raises(DatasetError, match="1 frames were added but not saved"):
        w.finalize()  # not silently dropped
    w.discard_episode()
    w.finalize()
    ds = LeRobotDataset(root)
    assert ds.num_frames == 1 and ds.intrinsics is None and ds.action_kinds is None
    np.testing.assert_array_equal(ds.action, np.ones((1, 6), np.float32))
    with pytest.raises(DatasetError, match="already exists"):
        LeRobotWriter(root, 30, "koch", ["front"], (32, 32), NAMES, NAMES)
    with pytest.raises(ConfigError, match=r"action_kinds \['continuous', 'angle'\]"):
        LeRobotWriter(
            tmp_path / "x",
            30,
            "k",
            ["front"],
            (32, 32),
            ["a", "b"],
            ["a", "b"],
            action_kinds=["continuous", "angle"],
        )
    with pytest.raises(ConfigError, match=r"intrinsics missing for cameras \['side'\]"):
        LeRobotWriter(
            tmp_path / "x", 30, "k", ["front", "side"], (32, 32), NAMES, NAMES, {"front": np.eye(3)}
        )
    with pytest.raises(ConfigError, match="fps must be a positive number, got inf"):
        LeRobotWriter(tmp_path / "x", float("inf"), "k", ["front"], (32, 32), NAMES, NAMES)
    flipped = intrinsics_from_fov(32, 32, 60.0) * np.array([[-1.0], [1.0], [1.0]])  # fx < 0
    with pytest.raises(ConfigError, match="intrinsics for 'front' must be a finite 3x3"):
        LeRobotWriter(tmp_path / "x", 30, "k", ["front"], (32, 32), NAMES, NAMES, {"front": flipped})
    with pytest.raises(ConfigError, match=r"depth cameras \['side'\] are not among cameras \['front'\]"):
        LeRobotWriter(tmp_path / "x", 30, "k", ["front"], (32, 32), NAMES, NAMES, depth_cameras=["side"])
    assert not (tmp_path / "x").exists()


def test_broken_datasets_raise_dataset_error_naming_the_problem(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        LeRobotDataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"meta/info\.json' is missing"):
        LeRobotDataset(tmp_path / "empty")

    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=8, image_size=(32, 32))
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())

    info_path.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match=r"codebase_version .v2\.1.; expected .v3\.0."):
        LeRobotDataset(root)
    feats = {k: v for k, v in info["features"].items() if k != "action"}
    info_path.write_text(json.dumps({**info, "features": feats}))
    with pytest.raises(DatasetError, match="no 'action' feature"):
        LeRobotDataset(root)
    info_path.write_text(json.dumps(info))

    video = root / "videos/observation.images.side/chunk-000/file-000.mp4"
    video.rename(video.with_suffix(".bak"))
    ds = LeRobotDataset(root)  # metadata is fine; the missing video shows when frames are decoded
    with pytest.raises(
        DatasetError, match=r"video file .*observation\.images\.side.*file-000\.mp4' is missing"
    ):
        ds.images("side")
    video.with_suffix(".bak").rename(video)

    (root / "meta/tasks.parquet").unlink()
    with pytest.raises(DatasetError, match=r"tasks\.parquet' is missing"):
        LeRobotDataset(root)


def test_synthetic_dataset_depth_and_no_intrinsics(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=5, fov_deg=None, depth=True)
    ds = LeRobotDataset(root)
    assert ds.intrinsics is None and ds.depth_cameras == ("front", "side")
    d = ds.depth("front")
    assert d.shape == (5, 64, 64) and d.dtype == np.float32
    np.testing.assert_allclose(np.unique(d), [0.6, 1.0], atol=1e-3)  # float16 storage
    np.testing.assert_array_equal(ds.depth("side", rows=[4, 0]), ds.depth("side")[[4, 0]])
    for rows in ([-1], [5]):  # a negative row is not the last map
        with pytest.raises(DatasetError, match=r"depth rows must lie in \[0, 5\)"):
            ds.depth("front", rows=rows)


def test_reader_and_writer_do_not_import_torch():
    code = (
        "import sys, nr3d_export.data.lerobot, nr3d_export.data.stats, nr3d_export.data.synthetic;"
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def _edit_episode_meta(root, episode: int, **values) -> None:
    p = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(p).to_pylist()
    rows[episode].update(values)
    pq.write_table(pa.Table.from_pylist(rows), p)


def test_episodes_on_the_same_video_frames_are_refused_not_left_undecoded(tmp_path):
    """Episode 1's from_timestamp pointing at episode 0's frames used to leave episode 0's rows as uninitialised
    memory: random pixels that trained silently."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=8, image_size=(32, 32))
    key = "videos/observation.images.front"
    _edit_episode_meta(root, 1, **{f"{key}/from_timestamp": 0.0, f"{key}/to_timestamp": 8 / 30})
    ds = LeRobotDataset(root)
    with pytest.raises(DatasetError, match=r"episode 1: .*frames \[0, 8\) .*which episode 0 already uses"):
        ds.images("front")
    _edit_episode_meta(root, 1, **{f"{key}/from_timestamp": -0.5, f"{key}/to_timestamp": -0.5 + 8 / 30})
    with pytest.raises(DatasetError, match="before the file's first frame"):
        LeRobotDataset(root).images("front")
    _edit_episode_meta(root, 1, **{"videos/observation.images.front/from_timestamp": None})
    with pytest.raises(DatasetError, match="must be numbers"):
        LeRobotDataset(root).images("front")
    np.testing.assert_array_equal(ds.images("side")[8:], LeRobotDataset(root).images("side")[8:])


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda i: i.update(fps=0), r"'fps' is 0; expected a number > 0"),
        (lambda i: i.update(fps="nan"), r"'fps' is 'nan'; expected a number > 0"),
        (lambda i: i["features"]["action"].pop("shape"), r"feature 'action' has shape None; expected \[D\]"),
        (
            lambda i: i["features"]["observation.state"].update(shape="6"),
            r"'observation.state' has shape '6'",
        ),
        (lambda i: i["features"].update({"observation.images.front": "video"}), r"are not mappings"),
        (lambda i: i.update(fps=True), r"'fps' is True; expected a number > 0"),  # not 1 Hz
    ],
)
def test_malformed_info_json_is_a_dataset_error(tmp_path, edit, needle):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=4, image_size=(32, 32))
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=needle):
        LeRobotDataset(root)


def test_info_json_that_is_not_an_object_is_a_dataset_error(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(32, 32))
    (root / "meta/info.json").write_text("[]")
    with pytest.raises(DatasetError, match=r"info\.json' holds a JSON list; expected an object"):
        LeRobotDataset(root)


@pytest.mark.parametrize(
    ("path", "needle"),
    [
        ("data/chunk-000/file-000.parquet", "data file"),
        ("meta/episodes/chunk-000/file-000.parquet", "episode metadata file"),
        ("meta/tasks.parquet", "task file"),
    ],
)
def test_a_truncated_parquet_file_is_a_dataset_error_naming_it(tmp_path, path, needle):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=4, image_size=(32, 32))
    f = root / path
    f.write_bytes(f.read_bytes()[:100])  # an interrupted copy
    with pytest.raises(DatasetError, match=rf"{needle} '.*{path}' is not a readable parquet file"):
        LeRobotDataset(root)


def _append_episode_row(root, **values) -> None:
    p = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(p).to_pylist()
    rows.append({**rows[-1], **values})
    pq.write_table(pa.Table.from_pylist(rows), p)


def test_episode_rows_without_frames_or_describing_one_episode_twice_are_refused_on_open(tmp_path):
    """A zero-length episode opened and then failed after training (validation divided by zero, compute_stats
    raised on an empty array); two rows for one episode opened as episodes [0, 0, 2]."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=4, image_size=(32, 32))
    _append_episode_row(root, episode_index=3, length=0, dataset_from_index=12, dataset_to_index=12)
    with pytest.raises(
        DatasetError, match=r"episode 3: .*gives it length 0 \(rows \[12, 12\)\); expected at least"
    ):
        LeRobotDataset(root)
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=4, image_size=(32, 32), overwrite=True)
    ep0 = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    _edit_episode_meta(root, 1, **ep0)  # rows [0, 4) twice, episode 1's rows [4, 8) left to none
    with pytest.raises(
        DatasetError, match=r"describes episode 0 twice \(rows \[0, 4\) and \[0, 4\)\); expected one row per"
    ):
        LeRobotDataset(root)
    _edit_episode_meta(root, 1, episode_index=1, length=None)
    with pytest.raises(
        DatasetError, match=r"file-000\.parquet', row 1: 'length' is None; expected an integer"
    ):
        LeRobotDataset(root)


def _edit_data(root, **columns) -> None:
    """Replace columns of the (only) data file: name -> new array or pyarrow array."""
    p = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    for name, values in columns.items():
        t = t.set_column(t.column_names.index(name), name, values)
    pq.write_table(t, p)


def test_data_files_that_disagree_with_their_metadata_are_refused_on_open(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=4, image_size=(32, 32))
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    index, episode = data.column("index").to_numpy(), data.column("episode_index").to_numpy()
    action = data.column("action").to_pylist()
    _edit_data(root, index=pa.array(np.where(index == 7, 9, index)))  # a gap: row 7 missing
    with pytest.raises(DatasetError, match=r"'index' column is not 0\.\.N-1 without gaps"):
        LeRobotDataset(root)
    _edit_data(root, index=pa.array(index), episode_index=pa.array(np.where(index == 2, 1, episode)))
    with pytest.raises(DatasetError, match=r"episode 0: metadata says rows \[0, 4\)"):
        LeRobotDataset(root)
    bad = [list(a) for a in action]
    bad[5][2] = float("nan")
    _edit_data(root, episode_index=pa.array(episode), action=pa.array(bad, data.schema.field("action").type))
    with pytest.raises(DatasetError, match="state or action contains NaN"):
        LeRobotDataset(root)
    _edit_data(root, action=data.column("action"))
    assert LeRobotDataset(root).num_frames == 8  # the files as written open
    ep = root / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(ep).slice(0, 1), ep)  # episode 1's rows belong to no episode
    with pytest.raises(DatasetError, match="episodes cover 4 frames; data files hold 8"):
        LeRobotDataset(root)


@pytest.mark.parametrize(
    ("edit", "read", "needle"),
    [
        (
            lambda i: i["features"]["observation.images.side"]["info"].update({"nr3d.intrinsics": [[1.0]]}),
            lambda ds: ds.intrinsics,
            "must be a finite 3x3 matrix",
        ),
        (
            lambda i: i["features"]["observation.images.front"]["info"]["nr3d.intrinsics"][0].__setitem__(
                0, float("nan")
            ),
            lambda ds: ds.intrinsics,
            "must be a finite 3x3 matrix",
        ),
        (
            lambda i: i["features"]["action"].update(info={"nr3d.action_kinds": ["continuous"] * 5}),
            lambda ds: ds.action_kinds,
            "has not one kind per action",
        ),
        # the writer, the exporter and nr3d-viz refuse these focal lengths: so does the reader
        (
            lambda i: i["features"]["observation.images.side"]["info"].update(
                {"nr3d.intrinsics": [[0, 0, 16], [0, 0, 16], [0, 0, 1]]}
            ),
            lambda ds: ds.intrinsics,
            r"'observation.images.side' \(camera 'side'\): nr3d.intrinsics has focal lengths fx = 0, fy = 0;"
            " expected positive",
        ),
        (
            lambda i: i["features"]["observation.images.front"]["info"].update(
                {"nr3d.intrinsics": [[30.0, 0, 16], [0, -30.0, 16], [0, 0, 1]]}
            ),
            lambda ds: ds.intrinsics,
            r"fy = -30.0; expected positive focal lengths",
        ),
        (
            lambda i: i["features"]["observation.images.front"]["info"].update({"nr3d.intrinsics": "fx=30"}),
            lambda ds: ds.intrinsics,
            r"must be a finite 3x3 matrix .* got 'fx=30'",
        ),
        (
            lambda i: i["features"]["observation.images.front"]["info"].update(
                {"nr3d.intrinsics": [[1, 2], [3]]}
            ),
            lambda ds: ds.intrinsics,
            r"must be a finite 3x3 matrix .* got \[\[1, 2\], \[3\]\]",
        ),
        (
            lambda i: i["features"]["observation.images.front"].update(info=["x"]),
            lambda ds: ds.intrinsics,
            r"features\['observation.images.front'\]\['info'\] is \['x'\]; expected a mapping",
        ),
        (
            lambda i: i["features"]["action"].update(info=["x"]),
            lambda ds: ds.action_kinds,
            r"features\['action'\]\['info'\] is \['x'\]; expected a mapping",
        ),
        (
            lambda i: i["features"]["action"].update(info={"nr3d.action_kinds": 6}),
            lambda ds: ds.action_kinds,
            r"nr3d.action_kinds 6 has not one kind per action; expected a list of 6",
        ),
        (
            lambda i: i.update(nr3d={"depth": ["front"]}),
            lambda ds: ds.depth_cameras,
            r"nr3d.depth is \['front'\]; expected a mapping",
        ),
    ],
)
def test_malformed_camera_and_action_metadata_is_a_dataset_error_when_read(tmp_path, edit, read, needle):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(32, 32))
    _edit_info(root, edit)
    with pytest.raises(DatasetError, match=needle):
        read(LeRobotDataset(root))


def test_a_dataset_without_episodes_is_refused_on_open(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(32, 32))
    for p in (root / "data/chunk-000/file-000.parquet", root / "meta/episodes/chunk-000/file-000.parquet"):
        pq.write_table(pq.read_table(p).slice(0, 0), p)
    with pytest.raises(DatasetError, match="holds no episodes"):
        LeRobotDataset(root)


def _edit_info(root, edit) -> None:
    p = root / "meta/info.json"
    info = json.loads(p.read_text())
    edit(info)
    p.write_text(json.dumps(info))


def test_an_episode_whose_video_is_a_frame_short_is_named_not_the_next_one(tmp_path):
    """Episode 1's video segment lacks its last frame (as LeRobot's metadata records it: to_timestamp, and the
    next episode's from_timestamp, one frame earlier). The error used to blame episode 2 for overlapping."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=8, image_size=(32, 32))
    fps, drop = 30.0, 15  # the last frame of episode 1 (rows 8..15) in the front camera's file
    video = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    cap, frames = cv2.VideoCapture(str(video)), []
    while (frame := cap.read())[0]:
        frames.append(frame[1])
    cap.release()
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (32, 32))
    for i, f in enumerate(frames):
        if i != drop:
            out.write(f)
    out.release()
    key = "videos/observation.images.front"
    _edit_episode_meta(root, 1, **{f"{key}/to_timestamp": 15 / fps})
    _edit_episode_meta(root, 2, **{f"{key}/from_timestamp": 15 / fps, f"{key}/to_timestamp": 23 / fps})
    ds = LeRobotDataset(root)
    with pytest.raises(DatasetError) as e:
        ds.images("front")
    msg = str(e.value)
    assert msg.startswith("episode 1, camera 'front': its segment of '") and "file-000.mp4' runs from" in msg
    assert "from_timestamp 0.2667 to to_timestamp 0.5000, 0.2333 s = 7.00 frames at fps 30" in msg
    assert "length is 8 frames; expected to_timestamp - from_timestamp = length / fps = 0.2667 s" in msg
    assert "(the segment is 1 frame(s) short); episode 2's segment" in msg
    assert msg.endswith("then overlaps episode 1's frames")
    assert ds.images("side").shape == (24, 32, 32, 3)  # the other camera is fine
    # within half a frame (how from_timestamp is read) is no error
    _edit_episode_meta(root, 1, **{f"{key}/to_timestamp": 15.6 / fps})
    _edit_episode_meta(root, 2, **{f"{key}/from_timestamp": 16 / fps, f"{key}/to_timestamp": 24 / fps})
    (root / "videos/observation.images.side/chunk-000/file-000.mp4").replace(video)
    assert LeRobotDataset(root).images("front").shape == (24, 32, 32, 3)
    # a segment end that disagrees with the length is only a diagnosis: the frames come from from_timestamp
    # and the length, so where nothing else is wrong the episode decodes as before
    _edit_episode_meta(root, 0, **{f"{key}/to_timestamp": float("nan")})
    _edit_episode_meta(root, 2, **{f"{key}/to_timestamp": 30 / fps})
    assert LeRobotDataset(root).images("front").shape == (24, 32, 32, 3)


@pytest.mark.parametrize(
    ("names", "given"),
    [
        (list(NAMES[:5]), r"\['j0\.pos', 'j1\.pos', 'j2\.pos', 'j3\.pos', 'j4\.pos'\] \(5 names\)"),
        ({"motors": [*NAMES, "extra"]}, r"\{'motors': \[.*'extra'\]\} \(7 names\)"),
        ("j0.pos", r"'j0\.pos' \(not a list of names\)"),
    ],
    ids=["short-list", "long-motors-dict", "a-string"],
)
@pytest.mark.parametrize("feature", ["action", "observation.state"])
def test_vector_names_of_the_wrong_length_are_refused(tmp_path, feature, names, given):
    """Names that do not match the shape used to be replaced by '0'..'5' silently, and those went into the
    exported spec as the served action names."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(32, 32))
    _edit_info(root, lambda i: i["features"][feature].update(names=names))
    with pytest.raises(
        DatasetError, match=rf"feature '{feature}' has shape \[6\] but names {given}; expected 6 strings"
    ):
        LeRobotDataset(root)


def test_vector_names_null_or_a_motors_dict_are_read(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(32, 32))
    _edit_info(root, lambda i: i["features"]["action"].update(names=None))
    _edit_info(root, lambda i: i["features"]["observation.state"].update(names={"motors": list(NAMES)}))
    ds = LeRobotDataset(root)
    assert ds.action_names == tuple(f"{i}" for i in range(6)) and ds.state_names == NAMES


@pytest.mark.parametrize(
    ("shape", "names"),
    [
        ([24, 40, 3], ["height", "width", "channels"]),  # what LeRobot and this writer write
        ([24, 40, 3], ["height", "width", "channel"]),  # LeRobot v2.0 ports
        ([24, 40, 3], None),
        ([3, 24, 40], None),
        ([3, 24, 40], ["channels", "height", "width"]),
        ([3, 24, 40], ["c", "h", "w"]),  # names that mark no channel axis: the 3 decides
    ],
)
def test_image_shape_is_read_like_lerobot(tmp_path, shape, names):
    """[3, H, W] without names used to be read as H=3, W=H: every frame resized to garbage, no error."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(24, 40))
    ref = LeRobotDataset(root).images("front")
    _edit_info(root, lambda i: i["features"]["observation.images.front"].update(shape=shape, names=names))
    ds = LeRobotDataset(root)
    assert ds.image_sizes["front"] == (24, 40)
    np.testing.assert_array_equal(ds.images("front"), ref)


@pytest.mark.parametrize(
    ("shape", "names", "needle"),
    [
        (
            [3, 5, 3],
            None,
            r"shape \[3, 5, 3\] and names None; cannot tell which axis holds the colour channels",
        ),
        ([24, 40, 1], None, r"shape \[24, 40, 1\] and names None; cannot tell which axis"),
        ([24, 40], None, r"shape \[24, 40\]; expected three positive integers"),
        ([24, 0, 3], None, r"shape \[24, 0, 3\]; expected three positive integers"),
        (
            [40, 24, 3],
            ["height", "width", "channels"],
            r"shape \[40, 24, 3\] .*so frames of 40x24 \(HxW\), but its info says"
            r" \{'video\.height': 24, 'video\.width': 40\}",
        ),
    ],
    ids=["3-at-both-ends", "no-3", "two-axes", "zero", "disagrees-with-video-info"],
)
def test_image_shapes_that_cannot_be_read_are_refused(tmp_path, shape, names, needle):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(24, 40))
    _edit_info(root, lambda i: i["features"]["observation.images.front"].update(shape=shape, names=names))
    with pytest.raises(DatasetError, match=r"feature 'observation\.images\.front' has " + needle):
        LeRobotDataset(root)


@pytest.mark.parametrize("video", [True, False])
def test_declared_image_size_is_checked_against_the_frames(tmp_path, video):
    """A shape that disagrees with the stored frames (and no video.height/width to catch it on open) used to
    be resized away silently."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(24, 40), video=video)

    def edit(i):
        f = i["features"]["observation.images.side"]
        f["shape"] = [32, 40, 3]
        for k in ("video.height", "video.width"):
            f["info"].pop(k, None)

    _edit_info(root, edit)
    ds = LeRobotDataset(root)
    assert ds.image_sizes["side"] == (32, 40)
    where = (
        r"video '.*observation\.images\.side/chunk-000/file-000\.mp4' \(camera 'side'\) has 24x40 \(HxW\) frames"
        if video
        else r"frame 0 of 'observation\.images\.side' \(camera 'side', in '.*file-000\.parquet'\) is 24x40"
    )
    with pytest.raises(DatasetError, match=where + r".*meta/info\.json declares 32x40"):
        ds.images("side", (16, 16))
    assert ds.images("front").shape == (4, 24, 40, 3)


@pytest.mark.parametrize("video", [True, False])
def test_a_single_observation_image_is_the_camera_image(tmp_path, video):
    """lerobot/pusht-style datasets name their one camera 'observation.image'; they used to be refused."""
    root = write_synthetic_dataset(
        tmp_path / "ds", episodes=2, frames=4, image_size=(32, 32), cameras=("front",), video=video
    )
    ref = LeRobotDataset(root).images("front")
    old, new = "observation.images.front", "observation.image"
    _edit_info(root, lambda i: i["features"].update({new: i["features"].pop(old)}))
    if video:
        (root / "videos" / old).rename(root / "videos" / new)
        p = root / "meta/episodes/chunk-000/file-000.parquet"
        t = pq.read_table(p)
        pq.write_table(t.rename_columns([c.replace(old, new) for c in t.column_names]), p)
    else:
        p = root / "data/chunk-000/file-000.parquet"
        t = pq.read_table(p)
        pq.write_table(t.rename_columns([c.replace(old, new) for c in t.column_names]), p)
    ds = LeRobotDataset(root)
    assert ds.cameras == ("image",) and ds.camera_keys == (new,) and ds.image_sizes == {"image": (32, 32)}
    np.testing.assert_array_equal(ds.images("image"), ref)
    np.testing.assert_allclose(ds.intrinsics["image"], intrinsics_from_fov(32, 32, 60.0), rtol=1e-6)
    assert ds.frame(5)["images"]["image"].shape == (32, 32, 3)

    _edit_info(root, lambda i: i["features"].update({"observation.images.image": i["features"][new]}))
    with pytest.raises(
        DatasetError, match=r"declares both 'observation\.image' and 'observation\.images\.image'"
    ):
        LeRobotDataset(root)


def _record_noise_png(root, lengths=(70, 50)):
    """PNG frames (dtype "image") of random noise, which PNG cannot shrink; returns the frames per camera."""
    rng = np.random.default_rng(3)
    written = {"front": [], "side": []}
    with LeRobotWriter(root, 30, "koch", ["front", "side"], (48, 64), NAMES, NAMES, video=False) as w:
        for n in lengths:
            for _ in range(n):
                imgs = {c: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for c in written}
                for c, img in imgs.items():
                    written[c].append(img)
                w.add_frame(imgs, rng.normal(size=6), rng.normal(size=6), "pick")
            w.save_episode()
    return {c: np.stack(v) for c, v in written.items()}


def test_opening_an_image_dataset_leaves_its_png_frames_on_disk(tmp_path):
    """The PNG bytes of an image-dtype dataset are read when a camera is decoded, one row group at a time, not
    held whole from the moment the dataset is opened."""
    root = tmp_path / "ds"
    written = _record_noise_png(root)
    data = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    assert data.metadata.num_row_groups == 2  # episodes of 70 and 50 frames, row groups of at most 100
    png_bytes = sum(
        len(cell["bytes"])
        for c in written
        for cell in data.read(columns=[f"observation.images.{c}"])[0].to_pylist()
    )
    assert png_bytes > 2_000_000  # noise: ~18 kB per frame and camera
    before = pa.total_allocated_bytes()
    ds = LeRobotDataset(root)
    held = pa.total_allocated_bytes() - before  # Arrow memory the open reader keeps
    assert held < 0.02 * png_bytes, (held, png_bytes)
    assert not any(isinstance(v, (pa.Table, pa.ChunkedArray, pa.Array)) for v in vars(ds).values())
    assert ds.num_frames == 120 and ds.state.shape == (120, 6)
    for c, frames in written.items():  # PNG is lossless: every frame back exactly, across the row groups
        np.testing.assert_array_equal(ds.images(c), frames)
    assert pa.total_allocated_bytes() - before < 0.02 * png_bytes  # nothing of the column kept after decoding


def test_recording_holds_one_episode_in_memory_not_the_dataset(tmp_path):
    """Each save_episode writes its PNG frames, rows and depth maps to disk: what the writer holds stays flat
    however many episodes are recorded (it used to keep every PNG and depth map until finalize)."""
    import tracemalloc

    rng = np.random.default_rng(5)
    size, n_eps, n = (48, 64), 10, 40
    frames = {c: rng.integers(0, 256, (n_eps, n, *size, 3), dtype=np.uint8) for c in ("front", "side")}
    depth = rng.uniform(0.2, 2.0, (n_eps, n, *size)).astype(np.float16)
    held = []
    w = LeRobotWriter(
        tmp_path / "ds",
        30,
        "koch",
        ["front", "side"],
        size,
        NAMES,
        NAMES,
        video=False,
        depth_cameras=["front"],
    )
    tracemalloc.start()
    try:
        for e in range(n_eps):
            for t in range(n):
                imgs = {c: frames[c][e, t] for c in frames}
                w.add_frame(imgs, np.zeros(6), np.zeros(6), "pick", depth={"front": depth[e, t]})
            w.save_episode()
            held.append(tracemalloc.get_traced_memory()[0] + pa.total_allocated_bytes())
    finally:
        tracemalloc.stop()
    root = w.finalize()
    per_episode = sum(f[0].nbytes for f in frames.values()) // 5  # ~PNG of noise (no compression) + depth
    assert held[-1] - held[1] < per_episode, (held, per_episode)  # old code: ~8 episodes' worth more
    ds = LeRobotDataset(root)
    np.testing.assert_array_equal(ds.images("side"), frames["side"].reshape(-1, *size, 3))
    np.testing.assert_array_equal(ds.depth("front"), depth.reshape(-1, *size).astype(np.float32))
    assert ds.num_frames == n_eps * n and not list(root.rglob(".depth-*"))


def test_a_failed_depth_write_loses_only_that_episode(tmp_path):
    """An OS error while saving an episode's depth (a full disk, here a directory where the file should be)
    is a DatasetError; nothing of that episode stays behind, and the recording goes on and finishes."""
    rng = np.random.default_rng(9)
    w = LeRobotWriter(
        tmp_path / "ds", 30, "koch", ["front"], (8, 10), NAMES, NAMES, video=False, depth_cameras=["front"]
    )
    depth = rng.uniform(0.2, 2.0, (3, 5, 8, 10)).astype(np.float16)

    def episode(e: int) -> None:
        for t in range(5):
            img = np.full((8, 10, 3), 10 * e + t, np.uint8)
            w.add_frame({"front": img}, np.full(6, e), np.zeros(6), f"task{e}", depth={"front": depth[e, t]})

    episode(0)
    w.save_episode()
    raw = w._depth_raw["front"]  # where the next episode's maps are appended
    kept = raw.read_bytes()
    raw.unlink()
    raw.mkdir()  # the append now fails with an OSError, as a full disk would
    episode(1)
    with pytest.raises(DatasetError, match=r"writing the depth maps failed.*the episode was not saved"):
        w.save_episode()
    raw.rmdir()
    raw.write_bytes(kept)
    w.discard_episode()
    episode(2)
    assert w.save_episode() == 1
    ds = LeRobotDataset(w.finalize())
    assert ds.num_frames == 10 and [e.tasks for e in ds.episodes] == [("task0",), ("task2",)]
    assert ds.info["total_tasks"] == 2  # the failed episode's task was not registered
    np.testing.assert_array_equal(ds.depth("front"), depth[[0, 2]].reshape(10, 8, 10).astype(np.float32))
    np.testing.assert_array_equal(ds.state[:, 0], [0] * 5 + [2] * 5)


def test_depth_rows_are_read_across_files_at_the_stored_precision(tmp_path):
    """``depth(camera, rows, dtype)`` reads only the rows asked for, from every depth file in order, and a
    broken depth file is a DatasetError naming it (depth pretraining used to hold all of it as float32)."""
    rng = np.random.default_rng(8)
    depth = rng.uniform(0.2, 2.0, (30, 16, 20)).astype(np.float16)
    root = tmp_path / "ds"
    with LeRobotWriter(
        root, 30, "koch", ["front"], (16, 20), NAMES, NAMES, video=False, depth_cameras=["front"]
    ) as w:
        for t in range(30):
            img = np.zeros((16, 20, 3), np.uint8)
            w.add_frame({"front": img}, np.zeros(6), np.zeros(6), "pick", depth={"front": depth[t]})
            if t in (11, 29):
                w.save_episode()
    first = root / "depth/observation.images.front/chunk-000/file-000.npy"
    np.save(first, depth[:12])  # the same maps in two files, as a longer recording would roll over
    np.save(first.with_name("file-001.npy"), depth[12:])
    ds = LeRobotDataset(root)
    rows = [29, 0, 11, 12, 12]
    got = ds.depth("front", rows, dtype=np.float16)
    assert got.dtype == np.float16 and got.shape == (5, 16, 20)
    np.testing.assert_array_equal(got, depth[rows])
    np.testing.assert_array_equal(ds.depth("front"), depth.astype(np.float32))
    with pytest.raises(DatasetError, match=r"rows must lie in \[0, 30\)"):
        ds.depth("front", [3, 30])
    first.write_bytes(b"not an npy file")
    with pytest.raises(DatasetError, match=r"file-000\.npy.*not a readable \.npy"):
        ds.depth("front")


def test_image_frames_land_on_their_index_rows_across_files_and_row_groups(tmp_path):
    """Data files from elsewhere: rows in any order, spread over several files and row groups; each decoded frame
    goes to the row of its ``index`` column, and a missing frame is reported by that index."""
    root = tmp_path / "ds"
    written = _record_noise_png(root, lengths=(9, 14))
    ref = LeRobotDataset(root)
    small = {c: ref.images(c, (24, 32)) for c in written}
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    order = np.random.default_rng(0).permutation(table.num_rows)
    path.unlink()
    for f, part in enumerate(np.array_split(order, 2)):
        pq.write_table(
            table.take(pa.array(part)), root / f"data/chunk-000/file-{f:03d}.parquet", row_group_size=4
        )
    assert pq.ParquetFile(root / "data/chunk-000/file-001.parquet").metadata.num_row_groups == 3
    ds = LeRobotDataset(root)
    np.testing.assert_array_equal(ds.state, ref.state)
    np.testing.assert_array_equal(ds.action, ref.action)
    for c, frames in written.items():
        np.testing.assert_array_equal(ds.images(c), frames)
        np.testing.assert_array_equal(ds.images(c, (24, 32)), small[c])
    with pytest.raises(
        DatasetError, match=r"file-000\.parquet' has 12 rows; it had 23 when the dataset was opened"
    ):
        ref.images("front", (12, 16))  # opened on the one file since replaced

    # frame 17's PNG cell emptied in the second file (where the shuffle put it): the error names frame 17
    second = root / "data/chunk-000/file-001.parquet"
    t = pq.read_table(second)
    col = "observation.images.side"
    cells = [
        None if i == 17 else cell for i, cell in zip(t["index"].to_pylist(), t[col].to_pylist(), strict=True)
    ]
    assert None in cells
    t = t.set_column(t.schema.get_field_index(col), col, pa.array(cells, t.schema.field(col).type))
    pq.write_table(t, second, row_group_size=4)
    ds = LeRobotDataset(root)
    np.testing.assert_array_equal(ds.images("front"), written["front"])
    with pytest.raises(DatasetError, match=r"frame 17 of 'observation\.images\.side': image bytes missing"):
        ds.images("side")


def test_decoded_frames_are_read_only_because_they_are_shared(tmp_path):
    """The trainer's datasets view the reader's cache: a caller writing into a frame would change them."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, frames=4, image_size=(32, 32))
    ds = LeRobotDataset(root)
    frames = ds.images("front")
    with pytest.raises(ValueError, match="read-only"):
        frames[0, 0, 0] = 0
    copy = frames.copy()
    copy[0, 0, 0] = 0  # a copy is the caller's own
    assert ds.images("front") is frames


@pytest.mark.parametrize("video", [True, False])
def test_frames_at_decodes_only_the_rows_asked_for(tmp_path, video):
    """The exporter's parity and calibration samples: a few frames of a dataset, without decoding and holding
    every frame at the model's size."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=7, image_size=(24, 32), video=video)
    rows = [20, 3, 3, 11, 0]  # any order, a row twice, rows from every episode (and video file position)
    fresh = LeRobotDataset(root)
    got = fresh.frames_at("front", rows, (12, 16))
    assert fresh._image_cache == {}  # nothing decoded in full, nothing kept
    ref = LeRobotDataset(root)
    np.testing.assert_array_equal(got, ref.images("front", (12, 16))[rows])
    np.testing.assert_array_equal(fresh.frames_at("side", [5]), ref.images("side")[[5]])
    assert fresh.frames_at("front", []).shape == (0, 24, 32, 3)
    with pytest.raises(DatasetError, match=r"frames \[21\] are out of range \[0, 21\)"):
        fresh.frames_at("front", [2, 21])


def test_frames_at_refuses_a_video_shorter_than_its_metadata_like_images(tmp_path):
    """A video that lost a frame mid-file: reading only up to the asked rows would hand back later frames one
    late, with no error. Both readers refuse it."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=8, image_size=(32, 32))
    video = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    cap, frames = cv2.VideoCapture(str(video)), []
    while (frame := cap.read())[0]:
        frames.append(frame[1])
    cap.release()
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (32, 32))
    for i, f in enumerate(frames):
        if i != 5:
            out.write(f)
    out.release()
    for read in (lambda ds: ds.images("front"), lambda ds: ds.frames_at("front", [1, 8])):
        with pytest.raises(DatasetError, match=r"has 23 frames; the episode metadata needs 24"):
            read(LeRobotDataset(root))
