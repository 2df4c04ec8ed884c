"""ACT head (Zhao et al.): a CVAE transformer encoder-decoder predicting a chunk of normalised actions.

Training: a style encoder over [CLS, state, a_1..a_T] gives q(z | a, s) = N(mu, sigma); z is sampled and the
decoder is trained to reconstruct the chunk; the KL(q || N(0, I)) term is weighted by ``kl_weight``.
Inference: z = 0 (the prior mean). Memory tokens: [latent, state, image tokens of every camera]; the decoder has
``chunk_size`` learned queries.
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import DecoderLayer, TransformerLayer, sine_pos_1d, sine_pos_2d


class ACTHead(nn.Module):
    def __init__(
        self,
        *,
        feat_channels: int,
        grid: tuple[int, int],
        n_cameras: int,
        state_dim: int,
        action_dim: int,
        chunk_size: int,
        dim: int,
        heads: int,
        ff: int,
        dropout: float,
        enc_layers: int,
        dec_layers: int,
        vae_enc_layers: int,
        latent_dim: int,
    ) -> None:
        super().__init__()
        self.latent_dim, self.chunk_size, self.state_dim = latent_dim, chunk_size, state_dim
        self.input_proj = nn.Conv2d(feat_channels, dim, 1)
        pos = torch.zeros(dim, *grid)
        pos[: dim - dim % 4] = sine_pos_2d(*grid, dim - dim % 4)
        self.register_buffer("img_pos", pos.flatten(1).t().unsqueeze(0), persistent=False)  # (1, hw, d)
        self.cam_embed = nn.Parameter(torch.randn(n_cameras, dim) * 0.02)
        self.state_proj = nn.Linear(state_dim, dim) if state_dim else None
        self.latent_proj = nn.Linear(latent_dim, dim)
        self.extra_pos = nn.Parameter(torch.randn(2, dim) * 0.02)  # latent token, state token
        self.encoder = nn.ModuleList(TransformerLayer(dim, heads, ff, dropout) for _ in range(enc_layers))
        self.query = nn.Parameter(torch.randn(chunk_size, dim) * 0.02)
        self.decoder = nn.ModuleList(DecoderLayer(dim, heads, ff, dropout) for _ in range(dec_layers))
        self.ln_out = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, action_dim)
        # CVAE style encoder (training only)
        self.vae = None
        if vae_enc_layers:
            self.vae = nn.ModuleDict(
                {
                    "action_proj": nn.Linear(action_dim, dim),
                    "layers": nn.ModuleList(
                        TransformerLayer(dim, heads, ff, dropout) for _ in range(vae_enc_layers)
                    ),
                    "latent_out": nn.Linear(dim, 2 * latent_dim),
                }
            )
            self.vae_cls = nn.Parameter(torch.randn(1, dim) * 0.02)
            self.vae_state_proj = nn.Linear(state_dim, dim) if state_dim else None
            self.register_buffer("vae_pos", sine_pos_1d(chunk_size + 2, dim).unsqueeze(0), persistent=False)

    def encode_latent(
        self, state: torch.Tensor | None, actions: torch.Tensor, is_pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | actions, state): (mu, logvar), each (B, latent)."""
        b = actions.shape[0]
        toks = [self.vae_cls.expand(b, 1, -1)]
        pad = [torch.zeros(b, 1, dtype=torch.bool, device=actions.device)]
        if self.vae_state_proj is not None and state is not None:
            toks.append(self.vae_state_proj(state).unsqueeze(1))
            pad.append(pad[0])
        toks.append(self.vae["action_proj"](actions))  # (B, T, d)
        pad.append(is_pad)
        x = torch.cat(toks, dim=1)  # (B, 1[+1]+T, d)
        key_pad = torch.cat(pad, dim=1)
        pos = self.vae_pos[:, : x.shape[1]]
        for layer in self.vae["layers"]:
            x = layer(x, pos, key_pad)
        mu, logvar = self.vae["latent_out"](x[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def forward(self, feats: torch.Tensor, state: torch.Tensor | None, z: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C, h, w), state (B, S) normalised or None, z (B, latent) -> (B, T, A) normalised."""
        b, n = feats.shape[:2]
        f = self.input_proj(feats.flatten(0, 1))  # (B*N, d, h, w)
        d = f.shape[1]
        img = f.flatten(2).transpose(1, 2).reshape(b, n, -1, d)  # (B, N, hw, d)
        img_pos = (self.img_pos.unsqueeze(1) + self.cam_embed[None, :, None, :]).reshape(
            1, -1, d
        )  # (1, N*hw, d)
        toks = [self.latent_proj(z).unsqueeze(1)]
        pos = [self.extra_pos[0:1].unsqueeze(0)]
        if self.state_proj is not None and state is not None:
            toks.append(self.state_proj(state).unsqueeze(1))
            pos.append(self.extra_pos[1:2].unsqueeze(0))
        mem = torch.cat([*toks, img.reshape(b, -1, d)], dim=1)  # (B, 1[+1]+N*hw, d)
        mem_pos = torch.cat([*pos, img_pos], dim=1)
        for layer in self.encoder:
            mem = layer(mem, mem_pos)
        qpos = self.query.unsqueeze(0)  # (1, T, d)
        x = torch.zeros_like(mem[:, :1]).expand(-1, self.chunk_size, -1)  # (B, T, d); keeps B symbolic
        for layer in self.decoder:
            x = layer(x, qpos, mem, mem_pos)
        return self.action_out(self.ln_out(x))  # (B, T, A)
