"""Pretraining the depth net M_depth on RGB-D pairs with a scale-and-shift-invariant disparity loss.

MiDaS-style: for each image, solve (s, t) = argmin Σ_valid (s·d_pred + t - d_gt)² by least squares (closed form,
2x2 normal equations), then take the MSE (or L1) of the aligned prediction. The policy then trains end to end
without depth supervision (paper Sec. 3.1.1: "optimised end-to-end ... without ground-truth depth").
Ground-truth disparity is 1 / depth on pixels with depth > 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch

from nr3d_serve.errors import ConfigError, DatasetError

from .model.policy import IMAGENET_MEAN, IMAGENET_STD


def _moments(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-image masked (mean pred, mean target, var pred, var target, cov, pixel count), each (B,)."""
    m = mask.float().flatten(1)
    p, g = pred.flatten(1), target.flatten(1)
    n = m.sum(1)
    n_safe = n.clamp(min=1.0)
    p_mean, g_mean = (m * p).sum(1) / n_safe, (m * g).sum(1) / n_safe
    pc, gc = m * (p - p_mean[:, None]), m * (g - g_mean[:, None])
    return p_mean, g_mean, (pc * pc).sum(1) / n_safe, (gc * gc).sum(1) / n_safe, (pc * gc).sum(1) / n_safe, n


def _scalable(p_mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """False where a prediction is constant to within rounding: it cannot be scaled (the best fit is the mean)."""
    return var > (1e-6 * p_mean) ** 2 + 1e-30


def align_scale_shift(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image least-squares (s, t), each (B,), so that s·pred + t ≈ target on ``mask``; inputs (B, H, W).

    The scale returned is |s|. The policy min-max normalises the net's disparity and turns it into pseudo
    depth as 1 - d_nor (pseudo_points.py), so a net whose output runs the other way (far bright, near dark)
    builds the point cloud inside out. A negative s would align such a reversed copy perfectly and score it
    0; with |s| the reversed copy keeps its orientation and is scored as the mirror image it is. Where the
    least-squares s is positive, nothing changes.

    Solved about the masked means (s = cov(pred, target) / var(pred), t = mean target - s·mean pred): the raw
    2x2 normal equations cancel catastrophically in float32 when the prediction's offset is large beside its
    spread, and the loss would then stop being zero for an affine copy of the target.
    """
    return _align(_moments(pred, target, mask))


def _align(moments: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """(|s|, t) from ``_moments`` (``align_scale_shift``)."""
    p_mean, g_mean, var, _var_g, cov, _n = moments
    ok = _scalable(p_mean, var)
    s = torch.where(ok, cov / torch.where(ok, var, torch.ones_like(var)), torch.zeros_like(var)).abs()
    return s, g_mean - s * p_mean


def ssi_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, kind: str = "mse"
) -> torch.Tensor:
    """Scale-and-shift-invariant loss between predicted and true disparity, (B, H, W) or (B, 1, H, W).

    Zero when ``pred`` is any increasing affine copy s·target + t (s > 0) of the target. An image whose
    prediction is anti-correlated with its target (correlation rho < 0) also pays 2·|rho| times its target's
    variance (mse) or standard deviation (l1). Aligned with |s| alone (``align_scale_shift``), a reversed
    prediction already scores worse than a constant one, but its gradient fades as it decorrelates: at rho =
    0 the aligned loss is flat. The linear term keeps pushing it through to the right sign. Images with
    rho >= 0 pay nothing extra.
    """
    if kind not in ("mse", "l1"):
        raise ConfigError(f"ssi_loss kind = {kind!r} is invalid: expected 'mse' or 'l1'")
    if pred.dim() == 4:
        pred, target = pred.squeeze(1), target.squeeze(1)
        mask = None if mask is None else mask.squeeze(1)
    if pred.shape != target.shape:
        raise ValueError(
            f"ssi_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape"
        )
    if mask is None:
        mask = torch.ones_like(target, dtype=torch.bool)
    moments = _moments(pred, target, mask)  # once, for the alignment and the sign term
    s, t = _align(moments)
    aligned = s.view(-1, 1, 1) * pred + t.view(-1, 1, 1)
    err = (aligned - target).abs() if kind == "l1" else (aligned - target).pow(2)
    m = mask.float()
    loss = (err * m).sum() / m.sum().clamp(min=1.0)
    p_mean, _g_mean, var_p, var_g, cov, n = moments
    ok = _scalable(p_mean, var_p) & (var_g > 0)
    denom = torch.where(ok, (var_p * var_g).sqrt(), torch.ones_like(var_p))
    rho = torch.where(ok, cov / denom, torch.zeros_like(cov))
    spread = var_g if kind == "mse" else var_g.sqrt()
    reversed_penalty = 2.0 * torch.relu(-rho) * spread
    return loss + (reversed_penalty * n).sum() / n.sum().clamp(min=1.0)


def depth_to_disparity(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(disparity, valid): 1 / depth where depth > 0 and finite, 0 elsewhere."""
    valid = torch.isfinite(depth) & (depth > 0)
    disp = torch.where(
        valid, 1.0 / torch.where(valid, depth, torch.ones_like(depth)), torch.zeros_like(depth)
    )
    return disp, valid


def _prepare(batch: Mapping[str, Any], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    if "images" not in batch or "depth" not in batch:
        raise DatasetError(f"depth pretraining batch needs 'images' and 'depth', it has {sorted(batch)}")
    img = torch.as_tensor(batch["images"], device=device)
    depth = torch.as_tensor(batch["depth"], device=device).float()
    if img.dim() == 5:  # (B, N, H, W, 3): every camera is an RGB-D pair of its own
        img, depth = img.flatten(0, 1), depth.flatten(0, 1)
    if img.dim() != 4 or img.shape[-1] != 3 or depth.shape != img.shape[:3]:
        raise DatasetError(
            f"depth pretraining: images {tuple(img.shape)} and depth {tuple(depth.shape)} must be"
            " (B, H, W, 3) uint8 and (B, H, W) metres (or with a camera axis N after B)"
        )
    x = img.permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return (x - mean) / std, depth


def pretrain_depth(
    model: torch.nn.Module,
    batches: Iterable[Mapping[str, Any]],
    steps: int,
    lr: float = 1e-3,
    *,
    kind: str = "mse",
    device: str | torch.device = "cpu",
) -> list[float]:
    """Train ``model.depth_net`` (an Nr3dPolicy) or ``model`` itself (a depth net) for ``steps`` steps.

    ``batches``: re-iterable of {"images": uint8 (B, [N,] H, W, 3), "depth": (B, [N,] H, W) metres, 0 = invalid};
    it is iterated again when exhausted. Images are normalised as the policy does. Returns the loss per step.
    """
    # an Nr3dPolicy always has the attribute: None for the 2D-only baseline, never the policy itself
    net = model.depth_net if hasattr(model, "depth_net") else model
    if net is None or not any(True for _ in net.parameters()):
        fusion = getattr(getattr(model, "cfg", None), "fusion", None)
        why = (
            "policy.fusion = 'none' (the 2D-only baseline) builds no depth net"
            if fusion == "none"
            else "the model has no depth net with parameters"
        )
        raise ConfigError(
            f"pretrain_depth: {why}; pass a policy with a 3D branch (fusion add, concat, cross_attn or"
            " self_attn) or a depth net itself"
        )
    if steps < 1:
        raise ConfigError(f"pretrain_depth steps = {steps!r} is invalid: expected an integer >= 1")
    device = torch.device(device)
    net.to(device).train()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    losses: list[float] = []
    it, fresh = iter(batches), True
    while len(losses) < steps:
        try:
            batch = next(it)
        except StopIteration:
            if fresh:  # a new pass yielded nothing: empty, or a one-shot generator that is used up
                raise DatasetError(
                    f"pretrain_depth: the batches ran out after {len(losses)} of {steps} steps;"
                    " pass a non-empty re-iterable (a list or a DataLoader)"
                ) from None
            it, fresh = iter(batches), True
            continue
        fresh = False
        rgb, depth = _prepare(batch, device)
        target, valid = depth_to_disparity(depth)
        loss = ssi_loss(net(rgb).squeeze(1), target, valid, kind)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses
