"""TorchPolicy: the torch model behind the project's one narrow interface (``spec``, ``infer(obs)``, ``reset()``).

Lets the simulator's evaluator and the tests drive a checkpoint exactly as they drive the ONNX runtime or a
remote service: images of any size are resized to the model's input size (intrinsics scaled with them).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch

from nr3d_serve.errors import InputError
from nr3d_serve.spec import ActionChunk, Observation, check_intrinsics, intrinsics_from_fov, scale_intrinsics

from .policy import Nr3dPolicy


class TorchPolicy:
    """Wraps an Nr3dPolicy (eval mode, no grad). ``seed`` fixes the diffusion noise sequence."""

    def __init__(self, policy: Nr3dPolicy, device: str | torch.device = "cpu", seed: int = 0) -> None:
        self.policy = policy.to(device).eval()
        self.device = torch.device(device)
        self.spec = policy.spec()
        self._seed = seed
        self.reset()

    def reset(self) -> None:
        self._gen = torch.Generator(device=self.device).manual_seed(self._seed)

    def _camera(self, obs: Observation, name: str) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.policy.cfg
        h, w = cfg.image_size
        if name not in obs.images:
            raise InputError(f"observation lacks camera {name!r}; the policy reads {list(cfg.cameras)}")
        img = np.asarray(obs.images[name])
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise InputError(
                f"camera {name!r}: expected an RGB uint8 (H, W, 3) image, got {img.dtype} {img.shape}"
            )
        k = None if obs.intrinsics is None else obs.intrinsics.get(name)
        if k is None:
            if self.spec.intrinsics_required and cfg.fov_deg is None:
                raise InputError(f"camera {name!r}: this policy needs intrinsics and has no fov_deg fallback")
            # implicit-mode models ignore intrinsics; explicit ones fall back to the configured field of view
            k = intrinsics_from_fov(img.shape[0], img.shape[1], cfg.implicit_fov_deg)
        k = np.asarray(k, dtype=np.float32)
        if k.shape != (3, 3):
            raise InputError(f"camera {name!r}: intrinsics must be a 3x3 matrix, got shape {k.shape}")
        check_intrinsics(k, f"intrinsics for camera {name!r}")  # as the service checks them
        if img.shape[:2] != (h, w):
            k = scale_intrinsics(k, w / img.shape[1], h / img.shape[0])
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return img, k

    @torch.no_grad()
    def infer(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        cfg = self.policy.cfg
        pairs = [self._camera(obs, name) for name in cfg.cameras]
        images = torch.from_numpy(np.stack([p[0] for p in pairs])[None]).to(self.device)  # (1, N, H, W, 3)
        intr = torch.from_numpy(np.stack([p[1] for p in pairs])[None]).to(self.device)  # (1, N, 3, 3)
        state = None
        if cfg.state_dim:
            s = np.asarray(obs.state, dtype=np.float32).reshape(-1)
            if s.shape != (cfg.state_dim,) or not np.isfinite(s).all():
                raise InputError(
                    f"state must be {cfg.state_dim} finite numbers {list(cfg.state_names)}, got {s}"
                )
            state = torch.from_numpy(s[None]).to(self.device)
        noise = None
        if cfg.head == "diffusion":
            shape = (1, cfg.chunk_size, cfg.action_dim)
            noise = torch.randn(shape, generator=self._gen, device=self.device)
        actions = self.policy(images, intr, state, noise)[0].cpu().numpy().astype(np.float32)
        return ActionChunk(
            actions=actions,
            names=cfg.action_names,
            seq=obs.seq,
            frame_stamp_ns=obs.stamp_ns,
            model_id=cfg.model_id,
            timing_ms={"model": (time.perf_counter() - t0) * 1e3},
        )
