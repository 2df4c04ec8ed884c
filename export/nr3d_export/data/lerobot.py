"""LeRobotDataset v3.0 on disk: a writer (used by the torch-free simulator recorder) and a reader (the trainer's).

Layout (one chunk/file index per stream here; the reader accepts many files per stream):

    meta/info.json                          codebase_version "v3.0", fps, features, totals, path templates
    meta/stats.json                         per-feature min / max / mean / std / count
    meta/tasks.parquet                      task_index, task
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, dataset_from_index/_to_index,
                                            data/ and videos/<key>/ chunk+file indices, from/to timestamps, tasks
    data/chunk-000/file-000.parquet         one row per frame, many episodes per file
    videos/observation.images.<cam>/chunk-000/file-000.mp4   episodes concatenated in order
    depth/observation.images.<cam>/chunk-000/file-000.npy    nr3d extension: float16 metres, (frames, H, W)

Camera intrinsics (3x3, pixels, at the stored resolution) live in
``info["features"]["observation.images.<cam>"]["info"]["nr3d.intrinsics"]`` when known.

This module must not import torch: the robot side writes datasets without it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nr3d_export.fileio import atomic_write_bytes, make_temp_dir
from nr3d_serve.errors import ConfigError, DatasetError
from nr3d_serve.spec import ACTION_KINDS

CODEBASE_VERSION = "v3.0"
IMAGE_PREFIX = "observation.images."
SINGLE_IMAGE_KEY = "observation.image"  # LeRobot datasets with one camera (pusht); read as camera "image"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEPTH_PATH = "depth/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.npy"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INTRINSICS_KEY = "nr3d.intrinsics"
# in features["action"]["info"]: one of "continuous" | "quaternion" | "binary" per action dimension
ACTION_KINDS_KEY = "nr3d.action_kinds"
# Index columns every v3.0 data file carries besides the feature columns.
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# Parquet row group of an image-dtype data file, in frames (as Hugging Face datasets writes image datasets): the
# reader decodes one row group of one camera's PNG column at a time, so this bounds its memory while decoding.
IMAGE_ROW_GROUP_ROWS = 100
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # LeRobot's "image" column
# rows per Arrow batch when streaming PNG cells for decoding
PNG_BATCH_ROWS = 16


def _vector_column(rows: np.ndarray) -> pa.Array:
    """(N, D) float32 -> fixed-size list column, the shape HF datasets writes for ``Sequence(length=D)``."""
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), rows.shape[1])


def _column_to_matrix(col: pa.ChunkedArray, dim: int, what: str) -> np.ndarray:
    """A list / fixed-size-list column -> (N, dim) float32, without a Python loop over rows."""
    arr = col.combine_chunks()
    if (
        pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
    ):
        flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
    else:
        flat = arr.to_numpy(zero_copy_only=False).astype(np.float32)
    if flat.size != len(arr) * dim:
        raise DatasetError(
            f"column {what!r} holds {flat.size} values for {len(arr)} rows; expected {dim} per row"
            " (the shape in meta/info.json)"
        )
    return flat.reshape(len(arr), dim)


def _names_of(feature: Mapping[str, Any], dim: int, key: str, info_path: Path) -> tuple[str, ...]:
    """Feature ``names`` as a flat tuple: v3.0 writes a list; some converted datasets a {"motors": [...]} dict.

    No names (null, or a dict of several lists) -> "0".."D-1". A list that does not hold D strings is refused:
    the names go into the exported spec as the served action names, so made-up ones would hide the mistake.
    """
    given = names = feature.get("names")
    if isinstance(names, Mapping):
        names = next(iter(names.values()), None) if len(names) == 1 else None
    if names is None:
        return tuple(f"{i}" for i in range(dim))
    if isinstance(names, (list, tuple)) and len(names) == dim and all(isinstance(n, str) for n in names):
        return tuple(names)
    count = f"{len(names)} names" if isinstance(names, (list, tuple)) else "not a list of names"
    raise DatasetError(
        f"{str(info_path)!r}: feature {key!r} has shape [{dim}] but names {given!r} ({count}); expected {dim}"
        " strings, one per dimension (fix the names in meta/info.json, or set them to null for '0'..'D-1')"
    )


def _vector_dim(feature: Mapping[str, Any], key: str, info_path: Path) -> int:
    """The length D of a vector feature declared with ``"shape": [D]``."""
    shape = feature.get("shape")
    if not (
        isinstance(shape, (list, tuple))
        and len(shape) == 1
        and isinstance(shape[0], int)
        and not isinstance(shape[0], bool)
        and shape[0] >= 1
    ):
        raise DatasetError(
            f"{str(info_path)!r}: feature {key!r} has shape {shape!r}; expected [D] with an integer D >= 1"
        )
    return int(shape[0])


def _image_hw(feature: Mapping[str, Any], key: str, info_path: Path) -> tuple[int, int]:
    """(H, W) of an image/video feature's three-axis ``shape``, read the way LeRobot reads it.

    Names decide when they mark a channel axis: last name "channel"/"channels" -> (H, W, C), first -> (C, H, W).
    Otherwise the channel axis is the first or last one of size 3; a shape with 3 at both ends, or at neither,
    is refused. ``info.video.height`` / ``video.width``, when given, must agree.
    """
    shape = feature.get("shape")
    if not (
        isinstance(shape, (list, tuple))
        and len(shape) == 3
        and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in shape)
    ):
        raise DatasetError(
            f"{str(info_path)!r}: feature {key!r} has shape {shape!r}; expected three positive integers,"
            " (H, W, 3) or (3, H, W)"
        )
    names = feature.get("names")
    marks = (
        [str(n).lower() in ("channel", "channels") for n in names]
        if isinstance(names, (list, tuple)) and len(names) == 3
        else [False, False, False]
    )
    if marks[2] and not marks[0]:
        channels_last = True
    elif marks[0] and not marks[2]:
        channels_last = False
    elif (shape[0] == 3) != (shape[2] == 3):
        channels_last = shape[2] == 3
    else:
        raise DatasetError(
            f"{str(info_path)!r}: feature {key!r} has shape {list(shape)} and names {names!r}; cannot tell which"
            ' axis holds the colour channels: expected names ["height", "width", "channels"] (or ["channels",'
            ' "height", "width"]), or a shape with 3 at exactly one end'
        )
    h, w = (shape[0], shape[1]) if channels_last else (shape[1], shape[2])
    info = feature.get("info") or {}
    declared = {"video.height": h, "video.width": w}
    wrong = {
        k: info[k] for k, v in declared.items() if isinstance(info, Mapping) and k in info and info[k] != v
    }
    if wrong:
        raise DatasetError(
            f"{str(info_path)!r}: feature {key!r} has shape {list(shape)} (names {names!r}), so frames of"
            f" {h}x{w} (HxW), but its info says {wrong}; expected the two to agree"
        )
    return int(h), int(w)


class _RunningStats:
    """Exact min / max / mean / std over rows (float64 sums); for images, per channel over pixels in [0, 1]."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.s = np.zeros(dim)
        self.ss = np.zeros(dim)
        self.lo = np.full(dim, np.inf)
        self.hi = np.full(dim, -np.inf)

    def update(self, rows: np.ndarray) -> None:  # rows (N, dim)
        rows = rows.astype(np.float64)
        self.n += rows.shape[0]
        self.s += rows.sum(0)
        self.ss += (rows * rows).sum(0)
        self.lo = np.minimum(self.lo, rows.min(0))
        self.hi = np.maximum(self.hi, rows.max(0))

    def update_pixels(self, hist: np.ndarray) -> None:
        """Add pixels given as per-channel counts of each uint8 value, (C, 256) (see :func:`_pixel_counts`)."""
        v = np.arange(256) / 255.0
        self.n += int(hist[0].sum())
        self.s += hist @ v
        self.ss += hist @ (v * v)
        seen = hist > 0
        self.lo = np.minimum(self.lo, np.where(seen, v, np.inf).min(1))
        self.hi = np.maximum(self.hi, np.where(seen, v, -np.inf).max(1))

    def to_dict(self, count: int, image: bool = False) -> dict[str, Any]:
        mean = self.s / max(self.n, 1)
        std = np.sqrt(np.maximum(self.ss / max(self.n, 1) - mean * mean, 0.0))
        out = {"min": self.lo, "max": self.hi, "mean": mean, "std": std}
        # LeRobot stores image stats as (C, 1, 1) so they broadcast over (C, H, W) tensors.
        shaped = {k: (v.reshape(-1, 1, 1) if image else v).tolist() for k, v in out.items()}
        return {**shaped, "count": [int(count)]}


def _pixel_counts(frames: Sequence[np.ndarray]) -> np.ndarray:
    """(3, 256) counts of each value per channel of uint8 (H, W, 3) frames, one frame at a time: exact image
    statistics without a float copy of the episode (8 bytes a value, 24x the frames with its square)."""
    hist = np.zeros((3, 256), np.int64)
    for f in frames:
        for ch in range(3):
            hist[ch] += np.bincount(f[..., ch].ravel(), minlength=256)
    return hist


@dataclass
class _Episode:
    images: dict[str, list[np.ndarray]] = field(default_factory=dict)
    depth: dict[str, list[np.ndarray]] = field(default_factory=dict)
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    tasks: list[str] = field(default_factory=list)


class LeRobotWriter:
    """Writes a LeRobotDataset v3.0 directory; nothing appears at ``root`` until :meth:`finalize` succeeds.

    Each :meth:`save_episode` streams that episode to disk (its rows and PNG frames appended to the data
    parquet, in row groups of at most ``IMAGE_ROW_GROUP_ROWS`` frames for PNG datasets; its video frames to the
    encoders; its depth maps to a raw file turned into the ``.npy`` at :meth:`finalize`), so memory holds one
    episode, not the dataset.

    ``cameras``: names (``front`` -> feature ``observation.images.front``); ``image_size``: (H, W) for all cameras
    or a dict per camera. ``intrinsics``: 3x3 pixel matrices at that size per camera, or None when unknown.
    ``video=False`` stores frames as lossless PNG bytes in the data parquet (LeRobot dtype "image") instead of
    lossy mp4v video. ``depth_cameras``: cameras whose ``add_frame(depth=...)`` maps (metres) are kept.
    Use as a context manager to discard the partial dataset on an exception.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        fps: float,
        robot_type: str,
        cameras: Sequence[str],
        image_size: tuple[int, int] | Mapping[str, tuple[int, int]],
        state_names: Sequence[str],
        action_names: Sequence[str],
        intrinsics: Mapping[str, np.ndarray] | None = None,
        *,
        video: bool = True,
        codec: str = "mp4v",
        depth_cameras: Sequence[str] = (),
        action_kinds: Sequence[str] | None = None,
        overwrite: bool = False,
    ) -> None:
        self.root = Path(root)
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise ConfigError(f"LeRobotWriter: fps must be a positive number, got {fps!r}")
        self.cameras = tuple(str(c) for c in cameras)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"LeRobotWriter: need one or more unique camera names, got {list(cameras)}")
        sizes = image_size if isinstance(image_size, Mapping) else dict.fromkeys(self.cameras, image_size)
        try:
            self.sizes = {c: (int(sizes[c][0]), int(sizes[c][1])) for c in self.cameras}
        except (KeyError, TypeError, IndexError, ValueError) as e:
            raise ConfigError(
                f"LeRobotWriter: image_size must be (H, W) per camera, got {image_size!r}"
            ) from e
        if any(h <= 0 or w <= 0 for h, w in self.sizes.values()):
            raise ConfigError(f"LeRobotWriter: image sizes must be positive, got {self.sizes}")
        if video and any(h % 2 or w % 2 for h, w in self.sizes.values()):
            # yuv420p halves both sides: OpenCV's writer silently crops an odd one, and the reader refuses it
            raise ConfigError(
                f"LeRobotWriter: video frames need even heights and widths, got {self.sizes};"
                " use even sizes or video=False (PNG frames)"
            )
        self.state_names = tuple(state_names)
        self.action_names = tuple(action_names)
        if not self.action_names:
            raise ConfigError("LeRobotWriter: at least one action name is required")
        self.action_kinds = None if action_kinds is None else tuple(action_kinds)
        if self.action_kinds is not None and (
            len(self.action_kinds) != len(self.action_names)
            or any(k not in ("continuous", "quaternion", "binary") for k in self.action_kinds)
        ):
            raise ConfigError(
                f"LeRobotWriter: action_kinds {list(self.action_kinds)} must give one of continuous / quaternion /"
                f" binary for each of the {len(self.action_names)} actions"
            )
        self.intrinsics: dict[str, np.ndarray] | None = None
        if intrinsics is not None:
            missing = [c for c in self.cameras if c not in intrinsics]
            if missing:
                raise ConfigError(f"LeRobotWriter: intrinsics missing for cameras {missing}")
            self.intrinsics = {}
            for c in self.cameras:
                k = np.asarray(intrinsics[c], dtype=np.float64)
                if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
                    raise ConfigError(
                        f"LeRobotWriter: intrinsics for {c!r} must be a finite 3x3, got {k.tolist()}"
                    )
                self.intrinsics[c] = k
        unknown = [c for c in depth_cameras if c not in self.cameras]
        if unknown:
            raise ConfigError(
                f"LeRobotWriter: depth cameras {unknown} are not among cameras {list(self.cameras)}"
            )
        self.depth_cameras = tuple(depth_cameras)
        self.fps = float(fps)
        self.robot_type = robot_type
        self.video = video
        self.codec = codec
        if self.root.exists() and not overwrite:
            raise DatasetError(
                f"dataset directory {str(self.root)!r} already exists; expected a new path, or replace it with"
                " overwrite=True (nr3d-sim record --overwrite)"
            )
        self.overwrite = overwrite
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = make_temp_dir(self.root.parent, prefix=f".{self.root.name}.partial-")
        self._episode = _Episode()
        self._data: pq.ParquetWriter | None = None  # opened by the first save_episode
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._writers: dict[str, cv2.VideoWriter] = {}
        self._depth_raw = {c: self._tmp / f".depth-{i}.f16" for i, c in enumerate(self.depth_cameras)}
        self._stats = {
            STATE_KEY: _RunningStats(len(self.state_names)),
            ACTION_KEY: _RunningStats(len(self.action_names)),
            **{IMAGE_PREFIX + c: _RunningStats(3) for c in self.cameras},
        }
        self._frames = 0
        self._closed = False
        self._broken = ""  # why the writer cannot go on (a write that failed half-way), or ""

    # -- recording ----------------------------------------------------------------------------------------
    def add_frame(
        self,
        images: Mapping[str, np.ndarray],
        state: Sequence[float] | np.ndarray,
        action: Sequence[float] | np.ndarray,
        task: str,
        depth: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Buffer one frame of the current episode (checked now, written by :meth:`save_episode`)."""
        self._check_open()
        for c in self.cameras:
            if c not in images:
                raise DatasetError(
                    f"add_frame: no image for camera {c!r}; expected cameras {list(self.cameras)}"
                )
            img = np.asarray(images[c])
            h, w = self.sizes[c]
            if img.dtype != np.uint8 or img.shape != (h, w, 3):
                raise DatasetError(
                    f"add_frame: camera {c!r} image is {img.dtype} {img.shape}; expected uint8 ({h}, {w}, 3) RGB"
                )
            self._episode.images.setdefault(c, []).append(img.copy())
        for c in self.depth_cameras:
            d = None if depth is None else depth.get(c)
            if d is None or np.asarray(d).shape != self.sizes[c]:
                got = None if d is None else np.asarray(d).shape
                raise DatasetError(
                    f"add_frame: depth for camera {c!r} is {got}; expected a {self.sizes[c]} map"
                )
            self._episode.depth.setdefault(c, []).append(np.asarray(d, dtype=np.float16))
        s = np.asarray(state, dtype=np.float32).reshape(-1)
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if s.shape != (len(self.state_names),) or not np.all(np.isfinite(s)):
            raise DatasetError(
                f"add_frame: state {s.tolist()} must be {len(self.state_names)} finite numbers"
            )
        if a.shape != (len(self.action_names),) or not np.all(np.isfinite(a)):
            raise DatasetError(
                f"add_frame: action {a.tolist()} must be {len(self.action_names)} finite numbers"
            )
        if not isinstance(task, str) or not task:
            raise DatasetError(f"add_frame: task must be a non-empty string, got {task!r}")
        self._episode.state.append(s)
        self._episode.action.append(a)
        self._episode.tasks.append(task)

    def discard_episode(self) -> None:
        """Drop the frames buffered since the last :meth:`save_episode` (e.g. a failed demonstration)."""
        self._episode = _Episode()

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def save_episode(self) -> int:
        """Write the buffered frames as one episode; returns its episode index.

        Everything that can fail without touching the disk (PNG encoding) comes first. Then the depth maps are
        appended (undone if that fails: the episode is simply not saved, and may be saved again or discarded),
        then the data rows and video frames, which cannot be taken back: a failure there leaves the writer
        unusable (DatasetError on every later call; ``abort()`` discards the partial dataset)."""
        self._check_open()
        ep = self._episode
        n = len(ep.action)
        if n == 0:
            raise DatasetError("save_episode: the current episode has no frames")
        e_idx = len(self._episodes)
        from_index = self._frames
        tasks = dict(self._tasks)  # registered only once the episode is saved
        task_idx = np.array([tasks.setdefault(t, len(tasks)) for t in ep.tasks], dtype=np.int64)
        row: dict[str, Any] = {
            "episode_index": e_idx,
            "length": n,
            "dataset_from_index": from_index,
            "dataset_to_index": from_index + n,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "tasks": list(dict.fromkeys(ep.tasks)),
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        cols: dict[str, pa.Array] = {}
        state = np.stack(ep.state) if self.state_names else np.zeros((n, 0), np.float32)
        action = np.stack(ep.action)
        if self.state_names:
            cols[STATE_KEY] = _vector_column(state)
        cols[ACTION_KEY] = _vector_column(action)
        cols["timestamp"] = pa.array(np.arange(n, dtype=np.float32) / np.float32(self.fps))
        cols["frame_index"] = pa.array(np.arange(n, dtype=np.int64))
        cols["episode_index"] = pa.array(np.full(n, e_idx, dtype=np.int64))
        cols["index"] = pa.array(np.arange(from_index, from_index + n, dtype=np.int64))
        cols["task_index"] = pa.array(task_idx)
        for c in self.cameras:
            key = IMAGE_PREFIX + c
            if self.video:
                row.update(
                    {
                        f"videos/{key}/chunk_index": 0,
                        f"videos/{key}/file_index": 0,
                        f"videos/{key}/from_timestamp": from_index / self.fps,
                        f"videos/{key}/to_timestamp": (from_index + n) / self.fps,
                    }
                )
            else:
                pngs = []
                for img in ep.images[c]:
                    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                    if not ok:
                        raise DatasetError(f"save_episode: PNG encoding failed for camera {c!r}")
                    pngs.append({"bytes": buf.tobytes(), "path": None})
                cols[key] = pa.array(pngs, _IMAGE_TYPE)
        table = pa.table(cols)
        pixels = {c: _pixel_counts(ep.images[c]) for c in self.cameras}  # before anything is written
        self._append_depth(ep)
        try:
            self._write_rows(table)
            if self.video:
                for c in self.cameras:
                    writer = self._video_writer(c)
                    for img in ep.images[c]:
                        writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))  # OpenCV expects BGR
        except Exception as e:
            self._broken = f"save_episode of episode {e_idx} failed after writing part of it ({e})"
            raise DatasetError(
                f"{self._broken}; the dataset cannot be finished: abort() and record again"
            ) from e
        for c in self.cameras:
            self._stats[IMAGE_PREFIX + c].update_pixels(pixels[c])
        if self.state_names:
            self._stats[STATE_KEY].update(state)
        self._stats[ACTION_KEY].update(action)
        self._tasks = tasks
        self._episodes.append(row)
        self._frames += n
        self._episode = _Episode()
        return e_idx

    def _append_depth(self, ep: _Episode) -> None:
        """Append the episode's depth maps to each camera's raw file; on failure cut every file back."""
        sizes = {c: p.stat().st_size if p.exists() else 0 for c, p in self._depth_raw.items()}
        try:
            for c in self.depth_cameras:
                with open(self._depth_raw[c], "ab") as f:
                    f.write(np.ascontiguousarray(np.stack(ep.depth[c]), dtype=np.float16).tobytes())
        except OSError as e:
            for c, size in sizes.items():
                with contextlib.suppress(OSError):
                    os.truncate(self._depth_raw[c], size)
            raise DatasetError(
                f"save_episode: writing the depth maps failed ({e}); the episode was not saved"
            ) from e

    # -- finishing --------------------------------------------------------------------------------------
    def finalize(self) -> Path:
        """Write metadata and data, then move the directory into place atomically; returns ``root``."""
        self._check_open()
        if self._episode.action:
            raise DatasetError(
                f"finalize: {len(self._episode.action)} frames were added but not saved;"
                " call save_episode() or discard_episode() first"
            )
        if not self._episodes:
            raise DatasetError("finalize: no episodes were saved")
        try:
            for w in self._writers.values():
                w.release()
            self._writers.clear()
            assert self._data is not None  # opened by the first save_episode
            self._data.close()
            self._data = None
            self._write_meta()
            for c in self.depth_cameras:
                self._write_depth(c)
        except BaseException as e:  # Ctrl-C too: the temp directory is half written
            self._broken = f"finalize failed ({e!r})"
            if not isinstance(e, Exception):
                raise
            raise DatasetError(f"{self._broken}; nothing was moved to {str(self.root)!r}: abort() it") from e
        if self.root.exists():  # only with overwrite=True (checked in __init__)
            old = self.root.with_name(f".{self.root.name}.old-{os.getpid()}")
            os.replace(self.root, old)
            try:
                os.replace(self._tmp, self.root)
            except BaseException as e:  # the old dataset goes back: root is never left missing
                os.replace(old, self.root)
                self._broken = f"finalize could not move the new dataset into place ({e!r})"
                if not isinstance(e, Exception):
                    raise
                raise DatasetError(
                    f"{self._broken}; {str(self.root)!r} still holds the old dataset: abort() the new one"
                ) from e
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self._tmp, self.root)
        self._closed = True
        return self.root

    def abort(self) -> None:
        """Discard everything written so far (the temp directory); ``root`` is left untouched."""
        for w in self._writers.values():
            w.release()
        self._writers.clear()
        if self._data is not None:
            self._data.close()
            self._data = None
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._closed = True

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self._closed:
            return
        if exc_type is None:
            try:
                self.finalize()
            except BaseException:
                if self._broken:  # cannot be finished: nothing outside the block can use the temp directory
                    self.abort()
                raise
        else:
            self.abort()

    def _check_open(self) -> None:
        if self._closed:
            raise DatasetError(f"LeRobotWriter for {str(self.root)!r} is already finalized or aborted")
        if self._broken:
            raise DatasetError(
                f"LeRobotWriter for {str(self.root)!r}: an earlier {self._broken}; abort() and record again"
            )

    def _video_writer(self, cam: str) -> cv2.VideoWriter:
        if cam not in self._writers:
            path = self._tmp / VIDEO_PATH.format(video_key=IMAGE_PREFIX + cam, chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            h, w = self.sizes[cam]
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*self.codec), self.fps, (w, h))
            if not writer.isOpened():
                raise DatasetError(
                    f"OpenCV cannot open a {self.codec!r} video writer for {str(path)!r};"
                    " use codec='mp4v' or video=False (PNG frames)"
                )
            self._writers[cam] = writer
        return self._writers[cam]

    def _write_rows(self, table: pa.Table) -> None:
        """Append one episode's rows to the data parquet (PNG datasets: row groups of IMAGE_ROW_GROUP_ROWS)."""
        if self._data is None:
            path = self._tmp / DATA_PATH.format(chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data = pq.ParquetWriter(path, table.schema)
        self._data.write_table(table, row_group_size=None if self.video else IMAGE_ROW_GROUP_ROWS)

    def _write_depth(self, cam: str) -> None:
        """The raw float16 maps saved episode by episode -> one (N, H, W) ``.npy``: the header, then the raw
        bytes copied in 16 MiB blocks (ordinary writes, so a full disk is an OSError, not a crash)."""
        h, w = self.sizes[cam]
        raw = self._depth_raw[cam]
        want = self._frames * h * w * 2
        if raw.stat().st_size != want:
            raise DatasetError(
                f"depth of camera {cam!r}: {raw.stat().st_size} bytes written for {self._frames} maps of {h}x{w}"
                f" (expected {want})"
            )
        path = self._tmp / DEPTH_PATH.format(video_key=IMAGE_PREFIX + cam, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float16)), "fortran_order": False}
        with open(path, "wb") as out, open(raw, "rb") as src:
            np.lib.format.write_array_header_1_0(out, {**header, "shape": (self._frames, h, w)})
            shutil.copyfileobj(src, out, 16 << 20)
        raw.unlink()

    def _features(self) -> dict[str, Any]:
        feats: dict[str, Any] = {}
        for c in self.cameras:
            h, w = self.sizes[c]
            info: dict[str, Any] = {}
            if self.video:
                info = {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": self.codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                }
            if self.intrinsics is not None:
                info[INTRINSICS_KEY] = self.intrinsics[c].tolist()
            feats[IMAGE_PREFIX + c] = {
                "dtype": "video" if self.video else "image",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": info,
            }
        if self.state_names:
            feats[STATE_KEY] = {
                "dtype": "float32",
                "shape": [len(self.state_names)],
                "names": list(self.state_names),
            }
        feats[ACTION_KEY] = {
            "dtype": "float32",
            "shape": [len(self.action_names)],
            "names": list(self.action_names),
        }
        if self.action_kinds is not None:
            feats[ACTION_KEY]["info"] = {ACTION_KINDS_KEY: list(self.action_kinds)}
        feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for k in ("frame_index", "episode_index", "index", "task_index"):
            feats[k] = {"dtype": "int64", "shape": [1], "names": None}
        return feats

    def _write_meta(self) -> None:
        n_ep = len(self._episodes)
        info: dict[str, Any] = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n_ep,
            "total_frames": self._frames,
            "total_tasks": len(self._tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": self.fps,
            "splits": {"train": f"0:{n_ep}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None,
            "features": self._features(),
        }
        if self.depth_cameras:
            info["nr3d"] = {
                "depth": {
                    "cameras": list(self.depth_cameras),
                    "path": DEPTH_PATH,
                    "unit": "m",
                    "dtype": "float16",
                }
            }
        atomic_write_bytes(self._tmp / "meta/info.json", json.dumps(info, indent=2).encode())
        stats = {k: s.to_dict(self._frames, image=k.startswith(IMAGE_PREFIX)) for k, s in self._stats.items()}
        if not self.state_names:
            stats.pop(STATE_KEY)
        atomic_write_bytes(self._tmp / "meta/stats.json", json.dumps(stats, indent=2).encode())
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        pq.write_table(
            pa.table(
                {
                    "task_index": pa.array([i for _, i in tasks], pa.int64()),
                    "task": pa.array([t for t, _ in tasks], pa.string()),
                }
            ),
            self._tmp / "meta/tasks.parquet",
        )
        ep_path = self._tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self._episodes), ep_path)


def _read_parquet(path: Path, what: str, columns: Sequence[str] | None = None) -> pa.Table:
    """``pq.read_table`` whose failures on a truncated or corrupt file are a DatasetError naming ``what`` file.

    ``columns``: only those of them that the file has (a missing one is reported by the caller)."""
    try:
        if columns is not None:
            names = pq.read_schema(path).names
            columns = [c for c in columns if c in names]
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(
            f"{what} {str(path)!r} is not a readable parquet file ({e}); expected an intact parquet file"
            " (truncated by an interrupted copy?)"
        ) from e


def _episode_int(r: Mapping[str, Any], key: str, where: str) -> int:
    """Integer column ``key`` of episode row ``r``; DatasetError naming ``where`` when it is null or not whole."""
    v = r.get(key)
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise DatasetError(f"{where}: {key!r} is {v!r}; expected an integer >= 0")
    return v


@dataclass(frozen=True)
class EpisodeInfo:
    """One episode: global frame rows ``[from_index, to_index)`` and the tasks it performs."""

    index: int
    length: int
    from_index: int
    to_index: int
    tasks: tuple[str, ...]


class LeRobotDataset:
    """Reads a LeRobotDataset v3.0 directory (written here or by LeRobot), validating it on open.

    Low-dimensional columns are loaded eagerly (arrays ordered by global frame index); image columns (PNG bytes
    in the data files) are not read until decoded. Images are decoded once per camera and size with OpenCV,
    straight into a preallocated uint8 (N, H, W, 3) array, and cached: see :meth:`images`.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset directory {str(self.root)!r} does not exist")
        info_path = self.root / "meta/info.json"
        if not info_path.is_file():
            raise DatasetError(f"{str(info_path)!r} is missing; expected a LeRobotDataset v3.0 directory")
        self._info_path = info_path
        try:
            info = json.loads(info_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{str(info_path)!r} is not valid JSON: {e}") from e
        if not isinstance(info, dict):
            raise DatasetError(
                f"{str(info_path)!r} holds a JSON {type(info).__name__}; expected an object with"
                " codebase_version, fps, features, ..."
            )
        self.info: dict[str, Any] = info
        version = self.info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise DatasetError(
                f"{str(info_path)!r} has codebase_version {version!r}; expected {CODEBASE_VERSION!r}"
                " (convert older LeRobot datasets with LeRobot's v2.1 -> v3.0 converter)"
            )
        feats = self.info.get("features")
        if not isinstance(feats, dict):
            raise DatasetError(f"{str(info_path)!r} has no 'features' mapping")
        self.features: dict[str, Any] = feats
        if isinstance(self.info.get("fps"), bool):  # float(True) would read as 1 Hz
            raise DatasetError(f"{str(info_path)!r}: 'fps' is {self.info['fps']!r}; expected a number > 0")
        try:
            self.fps = float(self.info["fps"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{str(info_path)!r}: 'fps' is missing or not a number") from e
        if not (math.isfinite(self.fps) and self.fps > 0):
            # video frames are located by from_timestamp * fps: 0 or NaN would put every episode on frame 0
            raise DatasetError(f"{str(info_path)!r}: 'fps' is {self.info['fps']!r}; expected a number > 0")
        bad = sorted(k for k, f in feats.items() if not isinstance(f, dict))
        if bad:
            raise DatasetError(
                f"{str(info_path)!r}: features {bad} are not mappings; expected {{'dtype': ..., 'shape': [...]}}"
            )
        self.camera_keys = tuple(
            k
            for k, f in feats.items()
            if (k.startswith(IMAGE_PREFIX) or k == SINGLE_IMAGE_KEY) and f.get("dtype") in ("video", "image")
        )
        if not self.camera_keys:
            raise DatasetError(
                f"{str(info_path)!r} declares no camera features; expected 'observation.images.<cam>' (or a"
                f" single 'observation.image') with dtype video or image, found features {sorted(feats)}"
            )
        if ACTION_KEY not in feats:
            raise DatasetError(f"{str(info_path)!r} has no 'action' feature; found features {sorted(feats)}")
        # 'observation.image' (one camera, e.g. lerobot/pusht) is the camera "image"
        self.cameras = tuple(
            "image" if k == SINGLE_IMAGE_KEY else k[len(IMAGE_PREFIX) :] for k in self.camera_keys
        )
        if len(set(self.cameras)) != len(self.cameras):
            raise DatasetError(
                f"{str(info_path)!r} declares both {SINGLE_IMAGE_KEY!r} and '{IMAGE_PREFIX}image', two cameras"
                " named 'image'; expected one of them"
            )
        self.image_sizes: dict[str, tuple[int, int]] = {}
        for c, k in zip(self.cameras, self.camera_keys, strict=True):
            # LeRobot writes (H, W, C) with names [height, width, channels]; a few datasets are channel-first.
            self.image_sizes[c] = _image_hw(feats[k], k, info_path)
        a_dim = _vector_dim(feats[ACTION_KEY], ACTION_KEY, info_path)
        self.action_names = _names_of(feats[ACTION_KEY], a_dim, ACTION_KEY, info_path)
        s_dim = _vector_dim(feats[STATE_KEY], STATE_KEY, info_path) if STATE_KEY in feats else 0
        self.state_names = _names_of(feats[STATE_KEY], s_dim, STATE_KEY, info_path) if s_dim else ()
        self._load_tables(s_dim, a_dim)
        self._image_cache: dict[tuple[str, tuple[int, int] | None], np.ndarray] = {}

    # -- metadata ---------------------------------------------------------------------------------------
    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the first camera (all cameras of datasets written here share one size)."""
        return self.image_sizes[self.cameras[0]]

    @property
    def num_frames(self) -> int:
        return int(self.action.shape[0])

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def intrinsics(self) -> dict[str, np.ndarray] | None:
        """Per-camera 3x3 float32 pixel intrinsics at the stored size, or None unless every camera has them."""
        out = {}
        for c, k in zip(self.cameras, self.camera_keys, strict=True):
            m = self._feature_info(k).get(INTRINSICS_KEY)
            if m is None:
                return None
            square = (
                isinstance(m, (list, tuple))
                and len(m) == 3
                and all(isinstance(row, (list, tuple)) and len(row) == 3 for row in m)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for row in m for v in row)
            )
            arr = np.asarray(m, dtype=np.float32) if square else None
            if arr is None or not np.all(np.isfinite(arr)):
                raise DatasetError(
                    f"{str(self._info_path)!r}: feature {k!r}: {INTRINSICS_KEY} must be a finite 3x3 matrix"
                    f" [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] of numbers, got {m!r}"
                )
            if not (arr[0, 0] > 0 and arr[1, 1] > 0):
                # a zero or negative focal length puts every pseudo-3D point at infinity or behind the camera
                raise DatasetError(
                    f"{str(self._info_path)!r}: feature {k!r} (camera {c!r}): {INTRINSICS_KEY} has focal lengths"
                    f" fx = {m[0][0]!r}, fy = {m[1][1]!r}; expected positive focal lengths (pixels)"
                )
            out[c] = arr
        return out

    @property
    def action_kinds(self) -> tuple[str, ...] | None:
        """Kinds of the action dimensions when the writer recorded them (nr3d extension), else None."""
        kinds = self._feature_info(ACTION_KEY).get(ACTION_KINDS_KEY)
        if kinds is None:
            return None
        if not isinstance(kinds, (list, tuple)) or len(kinds) != len(self.action_names):
            raise DatasetError(
                f"{str(self._info_path)!r}: features['action'] {ACTION_KINDS_KEY} {kinds!r} has not one kind per"
                f" action; expected a list of {len(self.action_names)} of {list(ACTION_KINDS)}"
            )
        bad = [k for k in kinds if k not in ACTION_KINDS]
        if bad:
            raise DatasetError(
                f"{str(self._info_path)!r}: features['action'] {ACTION_KINDS_KEY} {list(kinds)!r} holds {bad!r};"
                f" expected each kind one of {list(ACTION_KINDS)}"
            )
        return tuple(kinds)

    @property
    def depth_cameras(self) -> tuple[str, ...]:
        """Cameras with recorded depth (nr3d extension: ``info["nr3d"]["depth"]["cameras"]``), else ()."""
        where = f"{str(self._info_path)!r}: nr3d"
        ext = self.info.get("nr3d")
        if ext is None:
            return ()
        if not isinstance(ext, Mapping):
            raise DatasetError(
                f"{where} is {ext!r}; expected a mapping such as {{'depth': {{'cameras': [...]}}}}"
            )
        depth = ext.get("depth")
        if depth is None:
            return ()
        if not isinstance(depth, Mapping):
            raise DatasetError(f"{where}.depth is {depth!r}; expected a mapping such as {{'cameras': [...]}}")
        cams = depth.get("cameras", ())
        if not (
            isinstance(cams, (list, tuple)) and all(isinstance(c, str) and c in self.cameras for c in cams)
        ):
            raise DatasetError(
                f"{where}.depth.cameras is {cams!r}; expected a list of the dataset's cameras {list(self.cameras)}"
            )
        return tuple(cams)

    def _feature_info(self, key: str) -> Mapping[str, Any]:
        """``features[key]["info"]`` (empty when absent); DatasetError when it is not a mapping."""
        info = self.features[key].get("info")
        if info is None:
            return {}
        if not isinstance(info, Mapping):
            raise DatasetError(
                f"{str(self._info_path)!r}: features[{key!r}]['info'] is {info!r}; expected a mapping"
                f" (e.g. {{{INTRINSICS_KEY!r}: ...}})"
            )
        return info

    def stats_json(self) -> dict[str, Any]:
        """meta/stats.json as written (empty dict when absent)."""
        p = self.root / "meta/stats.json"
        return json.loads(p.read_text()) if p.is_file() else {}

    # -- frames -----------------------------------------------------------------------------------------
    def episode_slice(self, episode: int) -> slice:
        ep = self.episodes[episode]
        return slice(ep.from_index, ep.to_index)

    def frame(self, i: int) -> dict[str, Any]:
        """Frame ``i`` (global index): images per camera at the stored size, state, action and indices."""
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range [0, {self.num_frames})")
        return {
            "images": {c: self.images(c)[i] for c in self.cameras},
            "state": self.state[i],
            "action": self.action[i],
            "timestamp": float(self.timestamp[i]),
            "frame_index": int(self.frame_index[i]),
            "episode_index": int(self.episode_index[i]),
            "task": self.tasks[int(self.task_index[i])] if self.tasks else "",
        }

    def episode(self, e: int) -> dict[str, Any]:
        """All frames of episode ``e`` as arrays: images {cam: (T, H, W, 3)}, state (T, S), action (T, A)."""
        sl = self.episode_slice(e)
        return {
            "images": {c: self.images(c)[sl] for c in self.cameras},
            "state": self.state[sl],
            "action": self.action[sl],
            "timestamp": self.timestamp[sl],
        }

    def images(self, camera: str, size: tuple[int, int] | None = None) -> np.ndarray:
        """All frames of ``camera`` as uint8 (N, H, W, 3) RGB, resized to ``size`` (H, W) if given; cached and
        read-only (shared by every caller: copy before editing)."""
        if camera not in self.cameras:
            raise DatasetError(f"camera {camera!r} is not in this dataset; it has {list(self.cameras)}")
        size = (
            None if size is None or tuple(size) == self.image_sizes[camera] else (int(size[0]), int(size[1]))
        )
        key = (camera, size)
        if key not in self._image_cache:
            arr = self._decode(camera, size)
            # read-only: the cache is shared (the trainer's datasets view it), so a caller writing into a frame
            # would change every later reader's data; copy before editing
            arr.setflags(write=False)
            self._image_cache[key] = arr
        return self._image_cache[key]

    def frames_at(self, camera: str, rows: Sequence[int], size: tuple[int, int] | None = None) -> np.ndarray:
        """Frames ``rows`` (global indices, any order) of ``camera`` as uint8 (len(rows), H, W, 3) RGB, resized to
        ``size`` if given, without caching: for a few frames of a large dataset (the exporter's parity and
        calibration samples), where :meth:`images` would convert, resize and hold every frame. Videos are still
        read to their end (the other frames decoded but not converted) and checked as :meth:`images` checks
        them; PNG frames not asked for are not decoded."""
        if camera not in self.cameras:
            raise DatasetError(f"camera {camera!r} is not in this dataset; it has {list(self.cameras)}")
        idx = [int(r) for r in rows]
        bad = [r for r in idx if not 0 <= r < self.num_frames]
        if bad:
            raise DatasetError(f"frames {bad[:5]} are out of range [0, {self.num_frames})")
        if not idx:
            h, w = size or self.image_sizes[camera]
            return np.empty((0, h, w, 3), np.uint8)
        size = None if size is None else (int(size[0]), int(size[1]))
        cached = self._image_cache.get((camera, None if size == self.image_sizes[camera] else size))
        if cached is not None:
            return cached[idx]
        distinct, where = np.unique(idx, return_inverse=True)  # a row asked twice is decoded once
        return self._decode(camera, size, distinct.tolist())[where]

    def depth(
        self, camera: str, rows: np.ndarray | Sequence[int] | None = None, dtype: Any = np.float32
    ) -> np.ndarray:
        """Ground-truth depth (metres) of ``camera`` as (N, H, W) ``dtype``, when the dataset recorded it.

        ``rows``: global frame indices to read (default: all). The files are memory-mapped, so only those rows
        are read and converted; ``dtype=np.float16`` keeps them at the stored precision (half the memory)."""
        if camera not in self.depth_cameras:
            raise DatasetError(f"dataset {str(self.root)!r} has no depth for camera {camera!r}")
        tmpl = self.info["nr3d"]["depth"].get("path", DEPTH_PATH)
        files = sorted((self.root / "depth" / (IMAGE_PREFIX + camera)).glob("chunk-*/file-*.npy"))
        if not files:
            raise DatasetError(f"depth files for {camera!r} are missing (expected {tmpl!r})")
        maps = []
        for f in files:
            try:
                m = np.load(f, mmap_mode="r")
            except (ValueError, OSError) as e:
                raise DatasetError(f"depth file {str(f)!r} is not a readable .npy array: {e}") from e
            if m.ndim != 3 or (maps and m.shape[1:] != maps[0].shape[1:]):
                raise DatasetError(f"depth file {str(f)!r} holds shape {m.shape}; expected (frames, H, W)")
            maps.append(m)
        total = sum(m.shape[0] for m in maps)
        if total != self.num_frames:
            raise DatasetError(f"depth for {camera!r} has {total} frames; expected {self.num_frames}")
        idx = np.arange(total) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= total):
            raise DatasetError(f"depth rows must lie in [0, {total}); got {idx.min()}..{idx.max()}")
        out = np.empty((idx.size, *maps[0].shape[1:]), dtype=dtype)
        starts = np.cumsum([0] + [m.shape[0] for m in maps])
        which = np.searchsorted(starts, idx, side="right") - 1  # the file each row is in
        for i, m in enumerate(maps):
            sel = np.flatnonzero(which == i)
            if sel.size:
                out[sel] = m[idx[sel] - starts[i]]
        return out

    # -- loading ----------------------------------------------------------------------------------------
    def _load_tables(self, s_dim: int, a_dim: int) -> None:
        data_files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not data_files:
            raise DatasetError(
                f"no data files under {str(self.root / 'data')!r}; expected {self.info.get('data_path', DATA_PATH)!r}"
            )
        need = [ACTION_KEY, *INDEX_COLUMNS] + ([STATE_KEY] if s_dim else [])
        # only the low-dimensional columns: PNG frames (dtype "image") stay on disk until decoded, see _decode
        tables = [_read_parquet(f, "data file", need) for f in data_files]
        for f, t in zip(data_files, tables, strict=True):
            missing = [k for k in need if k not in t.column_names]
            if missing:
                raise DatasetError(f"data file {str(f)!r} lacks columns {missing}")
        table = pa.concat_tables(tables, promote_options="permissive")
        # each file's rows in file order -> their global rows (the index column, checked below to be 0..N-1)
        self._data_files = [
            (f, t.column("index").to_numpy()) for f, t in zip(data_files, tables, strict=True)
        ]
        order = np.argsort(table.column("index").to_numpy(), kind="stable")
        table = table.take(pa.array(order))
        self.action = _column_to_matrix(table.column(ACTION_KEY), a_dim, ACTION_KEY)
        self.state = (
            _column_to_matrix(table.column(STATE_KEY), s_dim, STATE_KEY)
            if s_dim
            else np.zeros((len(self.action), 0), np.float32)
        )
        self.timestamp = table.column("timestamp").to_numpy().astype(np.float64)
        self.frame_index = table.column("frame_index").to_numpy().astype(np.int64)
        self.episode_index = table.column("episode_index").to_numpy().astype(np.int64)
        self.task_index = table.column("task_index").to_numpy().astype(np.int64)
        index = table.column("index").to_numpy()
        if not np.array_equal(index, np.arange(len(index))):
            raise DatasetError("data files: the 'index' column is not 0..N-1 without gaps")
        if not (np.all(np.isfinite(self.action)) and np.all(np.isfinite(self.state))):
            raise DatasetError("data files: state or action contains NaN or infinite values")
        self.tasks = self._load_tasks()
        self._episode_rows = self._load_episodes()
        self.episodes = []
        seen: dict[int, EpisodeInfo] = {}
        for r in self._episode_rows:
            ep = EpisodeInfo(
                index=r["episode_index"],
                length=r["length"],
                from_index=r["dataset_from_index"],
                to_index=r["dataset_to_index"],
                tasks=tuple(r.get("tasks") or ()),
            )
            if ep.index in seen:
                other = seen[ep.index]
                raise DatasetError(
                    f"{str(self.root / 'meta/episodes')!r} describes episode {ep.index} twice (rows [{other.from_index},"
                    f" {other.to_index}) and [{ep.from_index}, {ep.to_index})); expected one row per episode"
                )
            seen[ep.index] = ep
            if ep.length == 0:
                # an episode without frames has no sample to train or validate on (validation would divide by 0)
                raise DatasetError(
                    f"episode {ep.index}: {str(self.root / 'meta/episodes')!r} gives it length {ep.length} (rows [{ep.from_index},"
                    f" {ep.to_index})); expected at least one frame per episode (drop the episode's row)"
                )
            rows = self.episode_index[ep.from_index : ep.to_index]
            if (
                ep.to_index - ep.from_index != ep.length
                or not np.all(rows == ep.index)
                or len(rows) != ep.length
            ):
                raise DatasetError(
                    f"episode {ep.index}: metadata says rows [{ep.from_index}, {ep.to_index}) (length {ep.length})"
                    " but the data files disagree"
                )
            self.episodes.append(ep)
        if not self.episodes:
            raise DatasetError(
                f"dataset {str(self.root)!r} holds no episodes (meta/episodes has no rows); expected at least one"
            )
        if sum(e.length for e in self.episodes) != self.num_frames:
            raise DatasetError(
                f"episodes cover {sum(e.length for e in self.episodes)} frames; data files hold {self.num_frames}"
            )
        # So the episodes' row ranges are disjoint and cover [0, N): each lies in [0, N) (indices >= 0, and a range
        # past the end would be short), its rows all name its episode, the episode indices are distinct, and the
        # lengths add up to N. Episodes need not be in row order.

    def _load_tasks(self) -> list[str]:
        p = self.root / "meta/tasks.parquet"
        if not p.is_file():
            raise DatasetError(f"{str(p)!r} is missing")
        t = _read_parquet(p, "task file")
        # Written here: columns task_index, task. Written by LeRobot via pandas: the task string is the index.
        name_col = next((c for c in ("task", "__index_level_0__") if c in t.column_names), None)
        if name_col is None or "task_index" not in t.column_names:
            raise DatasetError(f"{str(p)!r} lacks task / task_index columns (has {t.column_names})")
        out = [""] * (int(max(t.column("task_index").to_pylist(), default=-1)) + 1)
        for i, name in zip(t.column("task_index").to_pylist(), t.column(name_col).to_pylist(), strict=True):
            out[int(i)] = str(name)
        return out

    def _load_episodes(self) -> list[dict[str, Any]]:
        files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(
                f"no episode metadata under {str(self.root / 'meta/episodes')!r}; expected {EPISODES_PATH!r}"
            )
        need = ("episode_index", "length", "dataset_from_index", "dataset_to_index")
        rows = []
        for f in files:
            for j, r in enumerate(_read_parquet(f, "episode metadata file").to_pylist()):
                missing = [k for k in need if k not in r]
                if missing:
                    raise DatasetError(f"episode metadata {str(f)!r} lacks columns {missing}")
                where = f"episode metadata {str(f)!r}, row {j}"
                rows.append({**r, **{k: _episode_int(r, k, where) for k in need}})
        return sorted(rows, key=lambda r: r["episode_index"])

    def _decode(
        self, camera: str, size: tuple[int, int] | None, rows: Sequence[int] | None = None
    ) -> np.ndarray:
        """Every frame of ``camera`` (N, H, W, 3) RGB, or only the global ``rows`` (distinct, in their order)."""
        key = self.camera_keys[self.cameras.index(camera)]
        h, w = size or self.image_sizes[camera]
        # global row -> where it goes in ``out``; None: every row, in order
        slot = None if rows is None else {int(r): j for j, r in enumerate(rows)}
        out = np.empty((self.num_frames if slot is None else len(slot), h, w, 3), dtype=np.uint8)

        def put(i: int, bgr: np.ndarray) -> None:
            if bgr.shape[:2] != (h, w):
                # INTER_AREA averages when shrinking (no aliasing); trainer and service resize the same way.
                bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out[i if slot is None else slot[i]])

        if self.features[key].get("dtype") == "image":
            self._decode_png(key, camera, put, slot)
            return out
        tmpl = self.info.get("video_path") or VIDEO_PATH
        # video file -> {frame number in the file: global row}; each file is then decoded once, in order.
        wanted: dict[Path, dict[int, int]] = {}
        spans: dict[int, str] = {}  # episode -> what is wrong with its segment (see _span_problem)
        for ep, r in zip(self.episodes, self._episode_rows, strict=True):
            try:
                path = self.root / tmpl.format(
                    video_key=key,
                    chunk_index=int(r[f"videos/{key}/chunk_index"]),
                    file_index=int(r[f"videos/{key}/file_index"]),
                )
                start = round(float(r[f"videos/{key}/from_timestamp"]) * self.fps)
            except KeyError as e:
                raise DatasetError(f"episode {ep.index} metadata lacks the video column {e.args[0]!r}") from e
            except (TypeError, ValueError, OverflowError) as e:
                raise DatasetError(
                    f"episode {ep.index} metadata: videos/{key}/ chunk_index, file_index and from_timestamp must"
                    f" be numbers ({e})"
                ) from e
            span = self._span_problem(ep, r, key, camera, path)
            if span is not None:
                spans[ep.index] = span
            rows = wanted.setdefault(path, {})
            taken = [k for k in range(start, start + ep.length) if k in rows]
            if start < 0 or taken:
                # two episodes on the same frames (or before the file's start) would leave rows undecoded
                owner = int(self.episode_index[rows[taken[0]]]) if taken else None
                if owner in spans:  # the earlier episode's own segment is the likely cause: say that first
                    raise DatasetError(
                        f"{spans[owner]}; episode {ep.index}'s segment, which starts where the file has it,"
                        f" then overlaps episode {owner}'s frames"
                    )
                where = f"which episode {owner} already uses" if taken else "before the file's first frame"
                raise DatasetError(
                    f"episode {ep.index}: videos/{key}/from_timestamp"
                    f" {float(r[f'videos/{key}/from_timestamp'])!r} puts it on frames"
                    f" [{start}, {start + ep.length}) of {str(path)!r}, {where}; expected each episode on"
                    f" frames of its own (from_timestamp * fps, fps {self.fps:g})"
                )
            rows.update({start + j: ep.from_index + j for j in range(ep.length)})
        for path, in_file in wanted.items():
            needed = max(in_file) + 1  # frames the metadata says the file has
            if slot is not None:  # only the asked rows are converted; every frame is still read (and counted)
                in_file = {k: i for k, i in in_file.items() if i in slot}
            n = self._read_video(
                path,
                lambda k, bgr, m=in_file: put(m[k], bgr) if k in m else None,
                (camera, self.image_sizes[camera]),
                frames=None if slot is None else set(in_file),
            )
            if n < needed:
                hint = "".join(f"; {m}" for m in spans.values())
                raise DatasetError(
                    f"video {str(path)!r} has {n} frames; the episode metadata needs {needed}{hint}"
                )
        return out

    def _span_problem(
        self, ep: EpisodeInfo, r: Mapping[str, Any], key: str, camera: str, path: Path
    ) -> str | None:
        """What is wrong with episode ``ep``'s video segment [from_timestamp, to_timestamp), or None: it should
        hold its ``length`` frames to the nearest frame (the rounding that places from_timestamp).

        Only a diagnosis: the frames are taken from from_timestamp and the length, so a segment that disagrees
        is reported only when it explains a failure (an overlap with the next episode, a video too short)."""
        t0, t1 = float(r[f"videos/{key}/from_timestamp"]), r.get(f"videos/{key}/to_timestamp")
        if t1 is None:
            return None
        try:
            t1 = float(t1)
        except (TypeError, ValueError):
            t1 = math.nan
        span = (t1 - t0) * self.fps
        if not math.isfinite(span):
            return (
                f"episode {ep.index} metadata: videos/{key}/to_timestamp"
                f" {r[f'videos/{key}/to_timestamp']!r} is not a finite number"
            )
        if round(span) == ep.length:
            return None
        off = round(span) - ep.length
        why = f"{-off} frame(s) short" if off < 0 else f"{off} frame(s) too long"
        return (
            f"episode {ep.index}, camera {camera!r}: its segment of {str(path)!r} runs from videos/{key}/"
            f"from_timestamp {t0:.4f} to to_timestamp {t1:.4f}, {t1 - t0:.4f} s = {span:.2f} frames at fps"
            f" {self.fps:g}, but the episode's length is {ep.length} frames; expected to_timestamp -"
            f" from_timestamp = length / fps = {ep.length / self.fps:.4f} s (the segment is {why})"
        )

    def _decode_png(
        self,
        key: str,
        camera: str,
        put: Callable[[int, np.ndarray], None],
        only: Mapping[int, int] | None = None,
    ) -> None:
        """Decode the image column ``key`` (dtype "image": struct<bytes, path> cells of PNG/JPEG bytes), calling
        ``put(global row, bgr)``. The column is streamed a few rows at a time (Arrow still reads one row group of
        it at once), so the encoded frames are never all in memory; each frame's bytes are viewed, not copied."""
        for path, rows in self._data_files:
            # no pre-buffering: it would read the whole column chunk of every row group up front
            pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
            if pf.metadata.num_rows != len(rows):
                raise DatasetError(
                    f"data file {str(path)!r} has {pf.metadata.num_rows} rows; it had {len(rows)} when the dataset"
                    " was opened (changed on disk since?)"
                )
            if key not in pf.schema_arrow.names:
                raise DatasetError(f"data file {str(path)!r} lacks the image column {key!r}")
            col_type = pf.schema_arrow.field(key).type
            if not (pa.types.is_struct(col_type) and col_type.get_field_index("bytes") >= 0):
                raise DatasetError(
                    f"data file {str(path)!r}: image column {key!r} is {col_type}; expected struct<bytes, path>"
                    " cells (LeRobot / Hugging Face Image)"
                )
            j = 0  # row within the file
            for batch in pf.iter_batches(batch_size=PNG_BATCH_ROWS, columns=[key], use_threads=False):
                # flatten() folds the struct's own nulls into its fields
                for cell in batch.column(0).flatten()[col_type.get_field_index("bytes")]:
                    i = int(rows[j])
                    j += 1
                    if only is not None and i not in only:  # a row not asked for: not decoded
                        continue
                    buf = cell.as_buffer() if cell.is_valid else None
                    img = (
                        cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
                        if buf is not None and buf.size
                        else None
                    )
                    if img is None:
                        raise DatasetError(f"frame {i} of {key!r}: image bytes missing or undecodable")
                    if img.shape[:2] != self.image_sizes[camera]:
                        raise DatasetError(
                            f"frame {i} of {key!r} (camera {camera!r}, in {str(path)!r}) is"
                            f" {img.shape[0]}x{img.shape[1]} (HxW); meta/info.json declares"
                            f" {self.image_sizes[camera][0]}x{self.image_sizes[camera][1]}"
                        )
                    put(i, img)
            del pf
            pa.default_memory_pool().release_unused()  # hand the file's read buffers back to the system

    @staticmethod
    def _read_video(
        path: Path,
        visit: Callable[[int, np.ndarray], None],
        expect: tuple[str, tuple[int, int]] | None = None,
        frames: set[int] | None = None,
    ) -> int:
        """Decode ``path`` sequentially, calling ``visit(k, bgr)`` for frame k; returns the frames read.

        ``expect``: (camera, (H, W)) the frames must have, as meta/info.json declares them. ``frames``: only these
        are converted and visited; the others are only grabbed (decoded, not converted), to the end of the file,
        so the count still tells a video too short for its metadata, and frames after a lost one are not
        taken for the ones the metadata names.
        """
        if not path.is_file():
            raise DatasetError(f"video file {str(path)!r} is missing")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise DatasetError(
                f"OpenCV cannot open {str(path)!r} (codec unsupported by this OpenCV build? AV1 videos from"
                " LeRobot may need re-encoding to mp4v/h264)"
            )
        k = 0
        try:
            while True:
                if frames is not None and k not in frames:
                    if not cap.grab():  # decoded (later frames depend on it), not converted
                        break
                    k += 1
                    continue
                ok, bgr = cap.read()
                if not ok:
                    break
                if expect is not None and bgr.shape[:2] != expect[1]:
                    raise DatasetError(
                        f"video {str(path)!r} (camera {expect[0]!r}) has {bgr.shape[0]}x{bgr.shape[1]} (HxW)"
                        f" frames; meta/info.json declares {expect[1][0]}x{expect[1][1]}"
                    )
                visit(k, bgr)
                k += 1
        finally:
            cap.release()
        return k
