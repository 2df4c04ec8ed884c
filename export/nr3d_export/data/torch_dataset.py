"""Behaviour-cloning samples with action chunks, in exactly the batch format of ``Nr3dPolicy.loss(batch)``.

For frame t of an episode: every camera's image (uint8, resized to the config's image size), its intrinsics
scaled to that size, state_t, and actions t..t+chunk-1, padded past the episode's end with the last action and
flagged in ``action_is_pad``. Everything is decoded once and held in memory, so a batch is a gather: on two CPU
cores the data path costs next to nothing beside the model.

The decoded frames exist once: the images of a dataset are the reader's arrays (``LeRobotDataset.images``, one
uint8 (N, H, W, 3) array per camera and size, all N frames), which ``torch.from_numpy`` views without a copy. The
training and validation ``BCDataset`` of one reader (and ``DepthPairs``) index their own rows of those same
arrays, and forked DataLoader workers share them copy-on-write (nothing writes to them).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from nr3d_export.config import PolicyConfig
from nr3d_export.data.lerobot import LeRobotDataset
from nr3d_serve.errors import DatasetError
from nr3d_serve.spec import crop_intrinsics, intrinsics_from_fov, scale_intrinsics


def stats_to_torch(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, torch.Tensor]]:
    """numpy statistics (``nr3d_export.data.stats``) -> the float32 tensors the policy stores as buffers."""
    return {
        k: {s: torch.as_tensor(np.asarray(v), dtype=torch.float32) for s, v in d.items()}
        for k, d in stats.items()
    }


def dataset_intrinsics(ds: LeRobotDataset, fov_deg: float | None) -> tuple[dict[str, np.ndarray], str]:
    """Per-camera 3x3 intrinsics at the stored size, and where they came from ("dataset" or "fov").

    A dataset without intrinsics (e.g. recorded by LeRobot) needs ``fov_deg``; the caller decides whether the
    policy needs them at all (implicit mode ignores them, but the batch keeps one format).
    """
    k = ds.intrinsics
    if k is not None:
        return k, "dataset"
    if fov_deg is None:
        raise DatasetError(
            f"dataset {str(ds.root)!r} stores no camera intrinsics; give a field of view (--fov DEG)"
            " or train in implicit mode (--intrinsics implicit)"
        )
    return {c: intrinsics_from_fov(*ds.image_sizes[c], fov_deg) for c in ds.cameras}, "fov"


def check_cameras(cfg: PolicyConfig, ds: LeRobotDataset, config_given_cameras: bool) -> None:
    """A config that names its cameras must find each of them in the dataset: all of the dataset's cameras or a
    subset of them (a one-camera policy from a two-camera recording); the order is the config's."""
    missing = [c for c in cfg.cameras if c not in ds.cameras]
    if config_given_cameras and missing:
        raise DatasetError(
            f"config cameras {missing} are not among the dataset's cameras {list(ds.cameras)}"
            f" ({str(ds.root)!r}): name some or all of those"
        )


def shared_images(
    ds: LeRobotDataset, cameras: Sequence[str], size: tuple[int, int]
) -> tuple[torch.Tensor, ...]:
    """The reader's decoded frames of ``cameras`` at ``size`` (H, W), one uint8 (N, H, W, 3) tensor per camera
    that views its cached array (no copy): every caller with the same reader shares one buffer per camera."""
    with warnings.catch_warnings():  # the cache is read-only; nothing here writes into these tensors
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return tuple(torch.from_numpy(ds.images(c, size)) for c in cameras)


class BCDataset(Dataset):
    """Chunked behaviour-cloning samples from the frames of ``episodes`` of a LeRobot dataset.

    ``intrinsics``: 3x3 per camera at the dataset's stored size (see :func:`dataset_intrinsics`).
    ``images``: per camera the reader's uint8 (N_all, H, W, 3) frames at the config's size, shared (not copied)
    with every other dataset built on ``ds``; ``frames`` are the global rows of this dataset's samples.
    ``augment``: random crops (``crop_scale`` of each side) resized back, intrinsics moved with them.
    """

    def __init__(
        self,
        ds: LeRobotDataset,
        cfg: PolicyConfig,
        intrinsics: dict[str, np.ndarray],
        episodes: Sequence[int] | None = None,
        *,
        augment: bool = False,
        crop_scale: float = 0.9,
        seed: int = 0,
    ) -> None:
        missing = [c for c in cfg.cameras if c not in ds.cameras]
        if missing:
            raise DatasetError(f"cameras {missing} of the config are not in the dataset's {list(ds.cameras)}")
        if ds.action.shape[1] != cfg.action_dim or ds.state.shape[1] != cfg.state_dim:
            raise DatasetError(
                f"dataset has state dim {ds.state.shape[1]} and action dim {ds.action.shape[1]};"
                f" config expects {cfg.state_dim} and {cfg.action_dim}"
            )
        self.cfg = cfg
        self.augment = augment
        self.crop_scale = crop_scale
        self._gen = torch.Generator().manual_seed(seed)
        H, W = cfg.image_size
        # per camera (config order) uint8 (N_all, H, W, 3): the reader's frames decoded once at the model's size,
        # viewed, not copied, so every BCDataset of one reader (training and validation) shares them
        self.images = shared_images(ds, cfg.cameras, (H, W))
        ks = []
        for c in cfg.cameras:
            h0, w0 = ds.image_sizes[c]
            ks.append(scale_intrinsics(intrinsics[c], W / w0, H / h0))
        self.intrinsics = torch.from_numpy(np.stack(ks)).float()  # (N_cam, 3, 3) at (H, W)
        self.state = torch.from_numpy(ds.state).float()  # (N_all, S)
        self.action = torch.from_numpy(ds.action).float()  # (N_all, A)
        eps = list(range(ds.num_episodes)) if episodes is None else list(episodes)
        if not eps:
            raise DatasetError("BCDataset: no episodes selected")
        frames, chunk_idx, pads = [], [], []
        offs = np.arange(cfg.chunk_size)
        for e in eps:
            ep = ds.episodes[e]
            t = np.arange(ep.from_index, ep.to_index)
            idx = t[:, None] + offs[None, :]  # (T_ep, chunk)
            pads.append(idx >= ep.to_index)
            chunk_idx.append(np.minimum(idx, ep.to_index - 1))  # past the end: repeat the last action
            frames.append(t)
        self.frames = torch.from_numpy(np.concatenate(frames))  # (N,) global rows of the samples
        self.chunk_idx = torch.from_numpy(np.concatenate(chunk_idx))  # (N, chunk)
        self.is_pad = torch.from_numpy(np.concatenate(pads))  # (N, chunk) bool
        self.episode_ids = tuple(eps)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        return {key: v[0] for key, v in self.batch(torch.tensor([k])).items()}

    def batch(self, ks: torch.Tensor) -> dict[str, torch.Tensor]:
        """Samples ``ks`` (B,) stacked: images (B,N,H,W,3) uint8, intrinsics (B,N,3,3), state (B,S),
        actions (B,T,A), action_is_pad (B,T) — the ``Nr3dPolicy.loss`` batch."""
        rows = self.frames[ks]  # (B,)
        images = torch.stack([im[rows] for im in self.images], dim=1)  # (B, N, H, W, 3), a new tensor
        intr = self.intrinsics.unsqueeze(0).expand(len(ks), -1, -1, -1).clone()  # (B, N, 3, 3)
        if self.augment:
            images, intr = self._random_crop(images, intr)
        return {
            "images": images,
            "intrinsics": intr,
            "state": self.state[rows],
            "actions": self.action[self.chunk_idx[ks]],  # (B, T, A)
            "action_is_pad": self.is_pad[ks],
        }

    def _random_crop(self, images: torch.Tensor, intr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, N, H, W, _ = images.shape
        ch, cw = max(1, round(H * self.crop_scale)), max(1, round(W * self.crop_scale))
        out = torch.empty_like(images)
        k_out = intr.numpy().copy()
        for b in range(B):
            for n in range(N):
                y0 = int(torch.randint(0, H - ch + 1, (1,), generator=self._gen))
                x0 = int(torch.randint(0, W - cw + 1, (1,), generator=self._gen))
                crop = (
                    images[b, n, y0 : y0 + ch, x0 : x0 + cw].permute(2, 0, 1)[None].float()
                )  # (1, 3, ch, cw)
                up = torch.nn.functional.interpolate(crop, size=(H, W), mode="bilinear", align_corners=False)
                out[b, n] = up[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8)
                # the crop moves the principal point, the resize scales focal lengths and principal point
                k_out[b, n] = scale_intrinsics(crop_intrinsics(k_out[b, n], x0, y0), W / cw, H / ch)
        return out, torch.from_numpy(k_out)


class DepthPairs:
    """RGB-D pairs for depth-net pretraining: a re-iterable of random batches {"images": uint8 (B, H, W, 3),
    "depth": float32 (B, H, W) metres} over the cameras that recorded depth, at the config's image size."""

    def __init__(
        self,
        ds: LeRobotDataset,
        cfg: PolicyConfig,
        episodes: Sequence[int] | None = None,
        *,
        batch_size: int = 8,
        batches_per_pass: int = 50,
        seed: int = 0,
    ) -> None:
        cams = [c for c in cfg.cameras if c in ds.depth_cameras]
        if not cams:
            raise DatasetError(
                f"dataset {str(ds.root)!r} has no depth for cameras {list(cfg.cameras)}; depth pretraining needs"
                " RGB-D pairs (record with depth, e.g. nr3d-sim record --depth)"
            )
        H, W = cfg.image_size
        eps = range(ds.num_episodes) if episodes is None else episodes
        rows = np.concatenate([np.arange(ds.episodes[e].from_index, ds.episodes[e].to_index) for e in eps])
        # held at the stored float16 (half of float32; 10466 frames x 2 cameras at 96x128: 0.5 GB), one batch
        # at a time converted to float32
        depth = np.empty((len(cams) * len(rows), H, W), np.float16)
        for j, c in enumerate(cams):
            d = ds.depth(c, rows, dtype=np.float16)
            out = depth[j * len(rows) : (j + 1) * len(rows)]
            if d.shape[1:] == (H, W):
                out[:] = d
            else:  # nearest neighbour: averaging depth across an object's edge would invent points in mid-air
                for k, x in enumerate(d):
                    out[k] = cv2.resize(x.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)
            del d
        # pair k is row rows[k % R] of camera k // R: the images are the reader's shared arrays, not a copy
        self.images = shared_images(ds, cams, (H, W))  # per camera (N_all, H, W, 3)
        self.rows = torch.from_numpy(rows)  # (R,)
        self.depth = torch.from_numpy(depth)  # (M, H, W) float16, M = cameras * R
        self.batch_size, self.batches_per_pass = batch_size, batches_per_pass
        self._gen = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        """The number of RGB-D pairs (cameras x frames)."""
        return int(self.depth.shape[0])

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        n_rows = len(self.rows)
        for _ in range(self.batches_per_pass):
            ks = torch.randint(len(self), (self.batch_size,), generator=self._gen)
            cams, rows = (ks // n_rows).tolist(), self.rows[ks % n_rows].tolist()
            images = torch.stack([self.images[c][r] for c, r in zip(cams, rows, strict=True)])  # (B, H, W, 3)
            yield {"images": images, "depth": self.depth[ks].float()}
