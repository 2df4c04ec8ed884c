"""Checkpoints: the config, the weights (normalisation statistics included), the step, the optimiser state.

A checkpoint is a plain dict of tensors, dicts, lists, strings and numbers, so it loads with
``torch.load(path, weights_only=True)`` (no pickled code). The config inside rebuilds the model on its own.
Writes are atomic (temporary file in the same directory, then ``os.replace``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from nr3d_serve.errors import CheckpointError, ConfigError

from .config import Nr3dConfig, config_from_dict, config_to_dict
from .fileio import atomic_write
from .model.policy import Nr3dPolicy

CHECKPOINT_FORMAT = "nr3d-checkpoint"
CHECKPOINT_FORMAT_VERSION = 1


@dataclass
class LoadedCheckpoint:
    policy: Nr3dPolicy  # in eval mode, on ``map_location``
    config: Nr3dConfig
    step: int = 0
    optimizer_state: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def nonfinite_weights(module: torch.nn.Module) -> list[str]:
    """Names of ``module``'s floating-point tensors (parameters and buffers) holding NaN or infinite values."""
    return [k for k, v in module.state_dict().items() if v.is_floating_point() and not v.isfinite().all()]


def save_checkpoint(
    path: str | os.PathLike[str],
    policy: Nr3dPolicy,
    cfg: Nr3dConfig,
    *,
    step: int = 0,
    optimizer_state: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write ``policy``'s weights with ``cfg`` to ``path`` atomically (no half-written file on any failure).

    ``extra`` must hold only tensors, dicts, lists, strings and numbers (e.g. RNG states, loss history).
    """
    path = Path(path)
    # unwrap DistributedDataParallel (.module) and torch.compile (._orig_mod) so keys stay those of Nr3dPolicy
    for _ in range(3):
        if isinstance(policy, Nr3dPolicy):
            break
        policy = getattr(policy, "module", None) or getattr(policy, "_orig_mod", policy)
    if not isinstance(policy, Nr3dPolicy):
        raise ConfigError(f"save_checkpoint needs an Nr3dPolicy, got {type(policy).__name__}")
    if cfg.policy != policy.cfg:
        raise ConfigError("save_checkpoint: cfg.policy differs from the config the policy was built with")
    state_dict = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "config": config_to_dict(cfg),
        "state_dict": state_dict,
        "step": int(step),
        "optimizer_state": optimizer_state,
        "extra": dict(extra or {}),
    }
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> LoadedCheckpoint:
    """Rebuild the policy of a checkpoint (eval mode). Missing, corrupt, foreign or newer-format files raise
    CheckpointError naming the file and the problem."""
    path = Path(path)
    where = f"checkpoint {str(path)!r}"
    if not path.is_file():
        raise CheckpointError(f"{where} does not exist" if not path.exists() else f"{where} is not a file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # zip, pickle and EOF errors of all kinds: the file is not a readable torch file
        raise CheckpointError(f"{where} is not a readable torch checkpoint (corrupt or foreign): {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        kind = (
            type(payload).__name__
            if not isinstance(payload, dict)
            else f"dict with keys {sorted(payload)[:6]}"
        )
        raise CheckpointError(
            f"{where} is not an nr3d checkpoint (found a {kind}; expected format {CHECKPOINT_FORMAT!r})"
        )
    version = payload.get("format_version")
    if not isinstance(version, int):
        raise CheckpointError(f"{where} has no integer format_version (got {version!r})")
    if version > CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{where} has format_version {version}, newer than this nr3d reads ({CHECKPOINT_FORMAT_VERSION});"
            " upgrade nr3d"
        )
    if not isinstance(payload.get("config"), dict):
        got = "none" if "config" not in payload else f"a {type(payload['config']).__name__}"
        raise CheckpointError(f"{where} holds no config dict (found {got}; expected config_to_dict's form)")
    try:
        cfg = config_from_dict(payload["config"])
    except (ConfigError, TypeError, ValueError) as e:  # e.g. a section that is a list, not a dict
        raise CheckpointError(f"{where} holds an invalid config: {e}") from e
    state_dict = payload.get("state_dict")
    if not isinstance(state_dict, dict):
        raise CheckpointError(f"{where} has no state_dict")
    bad = [k for k, v in state_dict.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(
            f"{where}: state_dict entries {bad[:3]!r} are not named tensors; expected parameter name -> tensor"
        )
    step, optimizer_state, extra = _check_fields(payload, where)
    try:
        policy = Nr3dPolicy(cfg.policy, load_weights=False)
        policy.load_state_dict(state_dict, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{where}: weights do not match the config inside it: {e}") from e
    policy.to(map_location).eval()
    return LoadedCheckpoint(
        policy=policy, config=cfg, step=step, optimizer_state=optimizer_state, extra=extra, path=path
    )


def _check_fields(payload: dict[str, Any], where: str) -> tuple[int, dict[str, Any] | None, dict[str, Any]]:
    """``step``, ``optimizer_state`` and ``extra`` of a payload, type-checked (CheckpointError naming the file)."""
    step = payload.get("step", 0)
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise CheckpointError(f"{where} has step {step!r}; expected an integer >= 0")
    opt = payload.get("optimizer_state")
    if opt is not None and not (
        isinstance(opt, dict)
        and isinstance(opt.get("state"), dict)
        and isinstance(opt.get("param_groups"), list)
    ):
        kind = (
            f"a dict with keys {sorted(map(str, opt))[:6]}"
            if isinstance(opt, dict)
            else f"a {type(opt).__name__}"
        )
        raise CheckpointError(
            f"{where} has an invalid optimizer_state ({kind}); expected None or an optimizer state_dict"
            " with 'state' and 'param_groups'"
        )
    extra = payload.get("extra")
    if extra is None:
        extra = {}
    if not isinstance(extra, dict):
        raise CheckpointError(f"{where} has extra of type {type(extra).__name__}; expected a dict")
    return step, opt, dict(extra)
