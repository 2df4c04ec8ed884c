"""Diffusion Policy head (Chi et al.): a 1-D conditional U-Net with FiLM, DDPM training, DDIM sampling.

Schedule: squared cosine (Nichol & Dhariwal), alpha_bar(t) = cos²(((t/T) + s) / (1 + s) · π/2), s = 0.008,
beta_t = min(1 - alpha_bar(t+1)/alpha_bar(t), 0.999). The network predicts the noise epsilon.
DDPM training:  x_t = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps,  loss = ||eps - eps_theta(x_t, t, c)||².
DDIM (eta = 0):  x0' = clip((x_t - sqrt(1-ab_t) eps') / sqrt(ab_t)),  eps'' = (x_t - sqrt(ab_t) x0') / sqrt(1-ab_t),
                 x_prev = sqrt(ab_prev) x0' + sqrt(1 - ab_prev) eps''   (eps recomputed from the clipped x0').
"""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn


def squared_cosine_alphas_cumprod(steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """alpha_bar_t for t = 0..steps-1 of the squared-cosine schedule, float64 for exactness, (steps,)."""

    def ab(t: float) -> float:
        return math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2

    betas = torch.tensor([min(1 - ab(i + 1) / ab(i), max_beta) for i in range(steps)], dtype=torch.float64)
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_timesteps(train_steps: int, sample_steps: int) -> list[int]:
    """Evenly spaced ("trailing") DDIM timesteps, descending, starting at T - 1: e.g. 100, 10 -> [99, 89, ..., 9].

    Sampling starts from pure noise, so the first step must be the noisiest training step: the "leading"
    spacing [90, 80, ..., 0] would hand the network pure noise labelled alpha_bar(90) (alpha_bar = 0.02 at
    T = 100, S = 10; 0.05 at S = 8, and far more at small T), which biases the first x0 estimate.
    """
    step = train_steps / sample_steps
    return [round(train_steps - i * step) - 1 for i in range(sample_steps)]


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step followed by an MLP (B,) -> (B, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / max(half - 1, 1))
        )
        arg = t.float()[:, None] * freq[None]  # (B, half)
        return self.mlp(torch.cat([arg.sin(), arg.cos()], dim=-1))


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, k: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias between them (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, k: int, groups: int) -> None:
        super().__init__()
        self.block1, self.block2 = Conv1dBlock(c_in, c_out, k, groups), Conv1dBlock(c_out, c_out, k, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)  # (B, C, T)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, C, 1) each
        h = self.block2(h * scale + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """eps_theta(x_t, t, c): (B, T, A) noisy normalised actions -> (B, T, A) predicted noise."""

    def __init__(
        self, action_dim: int, cond_dim: int, down_dims: tuple[int, ...], k: int, groups: int, step_dim: int
    ) -> None:
        super().__init__()
        self.step_embed = StepEmbedding(step_dim)
        cd = step_dim + cond_dim
        dims = (action_dim, *down_dims)
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(itertools.pairwise(dims)):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(a, b, cd, k, groups),
                        FiLMResBlock(b, b, cd, k, groups),
                        nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [FiLMResBlock(mid, mid, cd, k, groups), FiLMResBlock(mid, mid, cd, k, groups)]
        )
        self.up = nn.ModuleList()
        rev = down_dims[::-1]
        for a, b in itertools.pairwise(rev):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(2 * a, b, cd, k, groups),
                        FiLMResBlock(b, b, cd, k, groups),
                        nn.ConvTranspose1d(b, b, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], k, groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.step_embed(t), cond], dim=-1)  # (B, step_dim + cond_dim)
        h = x.transpose(1, 2)  # (B, A, T)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)  # (B, C_i, T / 2^i)
        for blk in self.mid:
            h = blk(h, c)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, c), c))
        return self.final(h).transpose(1, 2)  # (B, T, A)


class SpatialSoftmax(nn.Module):
    """Keypoints from a feature map: softmax over space per channel, expected (x, y) in [-1, 1].

    (B, C, h, w) -> (B, 2K) after a 1x1 conv to K keypoint channels.
    """

    def __init__(self, channels: int, keypoints: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.kp = nn.Conv2d(channels, keypoints, 1)
        h, w = grid
        ys = (torch.arange(h, dtype=torch.float32) + 0.5) / h * 2 - 1
        xs = (torch.arange(w, dtype=torch.float32) + 0.5) / w * 2 - 1
        coords = torch.stack([xs[None, :].expand(h, w), ys[:, None].expand(h, w)], dim=-1).reshape(h * w, 2)
        self.register_buffer("coords", coords, persistent=False)  # (hw, 2)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        att = F.softmax(self.kp(f).flatten(2), dim=-1)  # (B, K, hw)
        return (att @ self.coords).flatten(1)  # (B, 2K)
