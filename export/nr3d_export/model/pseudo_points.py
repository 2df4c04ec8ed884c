"""Pseudo point cloud generator (paper Sec. 3.1.1): relative disparity -> normalised -> inverted -> back-projected.

    d_nor = (d_pred - min d_pred) / (max d_pred - min d_pred)          (per image; affine-invariant)
    d_r   = 1 - d_nor                                                   (disparity -> depth-like order)
    d     = near + (far - near) · d_r                                   (near=0, far=1: the paper's exact form)
    X = d (u - cx) / fx,   Y = d (v - cy) / fy,   Z = d                  (Eq. backproj, pinhole model)

Pixel coordinates are pixel centres, u = column + 0.5, v = row + 0.5, matching
``nr3d_serve.spec.intrinsics_from_fov`` (cx = W/2 is the image centre). The range ``near > 0`` keeps the nearest
pixels' rays apart: with the paper's d_r = 0 every nearest point collapses onto the optical axis (X = Y = 0).
"""

from __future__ import annotations

import math

import torch
from torch import nn

DEFAULT_DEPTH_RANGE: tuple[float, float] = (0.25, 1.0)
PAPER_DEPTH_RANGE: tuple[float, float] = (0.0, 1.0)


def normalize_disparity(disparity: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per-image min-max normalisation of (B, 1, H, W) disparity into [0, 1].

    A constant image (max == min) gives 0 everywhere instead of NaN: the range is clamped at ``eps``.
    """
    flat = disparity.flatten(1)  # (B, H*W)
    lo = flat.amin(dim=1).view(-1, 1, 1, 1)
    hi = flat.amax(dim=1).view(-1, 1, 1, 1)
    return (disparity - lo) / (hi - lo).clamp(min=eps)


def pixel_grid(
    height: int, width: int, device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates u (1, 1, H, W) and v (1, 1, H, W): column + 0.5 and row + 0.5."""
    u = torch.arange(width, dtype=torch.float32, device=device) + 0.5
    v = torch.arange(height, dtype=torch.float32, device=device) + 0.5
    return u.view(1, 1, 1, width).expand(1, 1, height, width), v.view(1, 1, height, 1).expand(
        1, 1, height, width
    )


def back_project(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Pinhole back-projection of (B, 1, H, W) depth with (B, 3, 3) intrinsics -> (B, 3, H, W) XYZ map."""
    _, _, h, w = depth.shape
    u, v = pixel_grid(h, w, depth.device)
    k = intrinsics.to(depth.dtype)
    fx, fy = k[:, 0, 0].view(-1, 1, 1, 1), k[:, 1, 1].view(-1, 1, 1, 1)
    cx, cy = k[:, 0, 2].view(-1, 1, 1, 1), k[:, 1, 2].view(-1, 1, 1, 1)
    x = depth * (u - cx) / fx
    y = depth * (v - cy) / fy
    return torch.cat([x, y, depth], dim=1)  # (B, 3, H, W)


def pseudo_point_map(
    disparity: torch.Tensor,
    intrinsics: torch.Tensor,
    depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
    eps: float = 1e-6,
) -> torch.Tensor:
    """The pseudo point cloud P = G_3d(I) as a (B, 3, H, W) coordinate map [X, Y, Z].

    ``disparity``: (B, 1, H, W) or (B, H, W) relative disparity (any scale s > 0 and shift t: the result is
    unchanged). ``intrinsics``: (B, 3, 3) pixel units at H x W. ``depth_range=(0, 1)`` is the paper's exact form.
    """
    if disparity.dim() == 3:
        disparity = disparity.unsqueeze(1)
    if disparity.dim() != 4 or disparity.shape[1] != 1:
        raise ValueError(f"disparity must be (B, 1, H, W) or (B, H, W), got {tuple(disparity.shape)}")
    if intrinsics.shape[-2:] != (3, 3) or intrinsics.dim() != 3:
        raise ValueError(f"intrinsics must be (B, 3, 3), got {tuple(intrinsics.shape)}")
    near, far = float(depth_range[0]), float(depth_range[1])
    d_r = 1.0 - normalize_disparity(disparity, eps)  # invert: near surfaces get small d_r
    depth = near + (far - near) * d_r  # (B, 1, H, W)
    return back_project(depth, intrinsics)


def focal_from_fov(height: int, fov_deg: float) -> float:
    """f = H / (2 tan(fovy / 2)) in pixels (the same prior as ``nr3d_serve.spec.intrinsics_from_fov``)."""
    return height / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


class ImplicitIntrinsics(nn.Module):
    """Learnable pinhole intrinsics for cameras whose calibration is unknown or wrong.

    One learnable log-scale per camera multiplies the focal length of a field-of-view prior (square pixels);
    the principal point is the image centre. Output (B, N, 3, 3) like the explicit intrinsics input.
    """

    def __init__(self, n_cameras: int, image_size: tuple[int, int], fov_deg: float) -> None:
        super().__init__()
        h, w = image_size
        self.f0 = focal_from_fov(h, fov_deg)
        self.cx, self.cy = w / 2.0, h / 2.0
        self.log_scale = nn.Parameter(torch.zeros(n_cameras))  # exp(0) = 1: start at the prior

    def forward(self, batch_like: torch.Tensor) -> torch.Tensor:
        n = self.log_scale.shape[0]
        f = self.f0 * torch.exp(self.log_scale)  # (N,)
        zero, one = torch.zeros_like(f), torch.ones_like(f)
        k = torch.stack([f, zero, zero + self.cx, zero, f, zero + self.cy, zero, zero, one], dim=-1)  # (N, 9)
        k = k.view(1, n, 3, 3)
        return k.expand(batch_like.shape[0], n, 3, 3)  # (B, N, 3, 3)
