"""Cross-modal fusion of 2D features F_2d and pseudo-3D features F_3d (paper Sec. 3.2), both (B, C, h, w).

add:        F = F_2d + F_3d                                   (the paper's best, and the default)
concat:     F = Conv1x1([F_2d, F_3d])                         (2C -> C)
cross_attn: F = F_2d + MHCA(F_2d, F_3d, F_3d)                  (2D queries, 3D keys/values; residual kept)
self_attn:  [T_2d', T_3d'] = SA([T_2d, T_3d]);  F = T_2d' + T_3d'  (one layer over both token sets; the two
            halves are summed back onto the grid so the output keeps the (B, C, h, w) shape)
none:       F = F_2d                                          (2D-only baseline; the policy builds no 3D branch)
pseudo3d:   F = F_3d                                          (ablation: the pseudo-3D branch alone; the policy
            never runs its 2D encoder, whose weights stay as initialised)
"""

from __future__ import annotations

import torch
from torch import nn

from nr3d_serve.errors import ConfigError

from .layers import Attention, TransformerLayer, sine_pos_2d


class AddFusion(nn.Module):
    def forward(self, f2: torch.Tensor, f3: torch.Tensor) -> torch.Tensor:
        return f2 + f3


class Pseudo3DOnly(nn.Module):
    """The pseudo-3D branch alone (an ablation): F = F_3d. ``Nr3dPolicy`` does not run the 2D encoder for it."""

    def forward(self, f2: torch.Tensor | None, f3: torch.Tensor) -> torch.Tensor:
        return f3


class ConcatFusion(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(2 * channels, channels, 1)

    def forward(self, f2: torch.Tensor, f3: torch.Tensor) -> torch.Tensor:
        return self.reduce(torch.cat([f2, f3], dim=1))  # (B, C, h, w)


def _pos_channels(c: int) -> int:
    return c - c % 4


class CrossAttnFusion(nn.Module):
    def __init__(self, channels: int, heads: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.ln_q, self.ln_kv = nn.LayerNorm(channels), nn.LayerNorm(channels)
        self.attn = Attention(channels, heads)
        pos = torch.zeros(channels, *grid)
        pos[: _pos_channels(channels)] = sine_pos_2d(*grid, _pos_channels(channels))
        self.register_buffer("pos", pos.flatten(1).t().unsqueeze(0), persistent=False)  # (1, L, C)

    def forward(self, f2: torch.Tensor, f3: torch.Tensor) -> torch.Tensor:
        b, c, h, w = f2.shape
        t2 = f2.flatten(2).transpose(1, 2)  # (B, L, C)
        t3 = f3.flatten(2).transpose(1, 2)
        y = t2 + self.attn(self.ln_q(t2) + self.pos, self.ln_kv(t3) + self.pos)
        return y.transpose(1, 2).reshape(b, c, h, w)


class SelfAttnFusion(nn.Module):
    def __init__(self, channels: int, heads: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.layer = TransformerLayer(channels, heads, 2 * channels, 0.0)
        self.modality = nn.Parameter(torch.zeros(2, 1, channels))  # which branch a token came from
        nn.init.normal_(self.modality, std=0.02)
        pos = torch.zeros(channels, *grid)
        pos[: _pos_channels(channels)] = sine_pos_2d(*grid, _pos_channels(channels))
        self.register_buffer("pos", pos.flatten(1).t().unsqueeze(0), persistent=False)  # (1, L, C)

    def forward(self, f2: torch.Tensor, f3: torch.Tensor) -> torch.Tensor:
        b, c, h, w = f2.shape
        t2 = f2.flatten(2).transpose(1, 2) + self.modality[0]  # (B, L, C)
        t3 = f3.flatten(2).transpose(1, 2) + self.modality[1]
        pos = torch.cat([self.pos, self.pos], dim=1)  # (1, 2L, C)
        y = self.layer(torch.cat([t2, t3], dim=1), pos)  # (B, 2L, C)
        n = h * w
        y = y[:, :n] + y[:, n:]  # (B, L, C)
        return y.transpose(1, 2).reshape(b, c, h, w)


def build_fusion(kind: str, channels: int, heads: int, grid: tuple[int, int]) -> nn.Module | None:
    """The explicit fusion registry; "none" returns None (no 3D branch at all)."""
    if kind == "add":
        return AddFusion()
    if kind == "concat":
        return ConcatFusion(channels)
    if kind == "cross_attn":
        return CrossAttnFusion(channels, _heads_for(channels, heads), grid)
    if kind == "self_attn":
        return SelfAttnFusion(channels, _heads_for(channels, heads), grid)
    if kind == "pseudo3d":
        return Pseudo3DOnly()
    if kind == "none":
        return None
    raise ConfigError(
        f"unknown fusion {kind!r}; expected one of ['add', 'concat', 'cross_attn', 'self_attn', 'none', 'pseudo3d']"
    )


def _heads_for(channels: int, heads: int) -> int:
    """The largest head count <= ``heads`` that divides the backbone's channels."""
    for h in range(min(heads, channels), 0, -1):
        if channels % h == 0:
            return h
    return 1
