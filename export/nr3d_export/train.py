"""Behaviour cloning of a NoReal3D policy on a LeRobot v3 dataset: the library function ``train`` and ``nr3d-train``.

    nr3d-train DATASET_DIR --config tiny --out runs/tiny.pt [--steps N] [--batch-size B] [--resume] ...

The config's interface (cameras, state/action names and kinds, fps) is replaced by the dataset's; the model's
image size stays the config's (frames are resized once when decoded). AdamW, linear warm-up then cosine decay,
gradient clipping, optional EMA, validation on held-out episodes, atomic periodic checkpoints (with optimizer and
RNG state, so ``--resume`` continues the same run) and a PNG of the loss curves beside the checkpoint.
Data-parallel under ``torchrun`` (DistributedDataParallel; gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from nr3d_export.checkpoint import load_checkpoint, nonfinite_weights, save_checkpoint
from nr3d_export.config import Nr3dConfig, apply_overrides, get_config, resolve_intrinsics_mode
from nr3d_export.data.lerobot import LeRobotDataset
from nr3d_export.data.stats import compute_stats
from nr3d_export.data.torch_dataset import (
    BCDataset,
    DepthPairs,
    check_cameras,
    dataset_intrinsics,
    stats_to_torch,
)
from nr3d_export.fileio import atomic_write, dir_write_problem
from nr3d_export.model.policy import Nr3dPolicy, build_policy
from nr3d_serve.errors import CheckpointError, ConfigError, DatasetError, Nr3dError

# Validation looks at no more than this many batches so that it stays cheap on two cores.
MAX_VAL_BATCHES = 8


class TrainingDiverged(Nr3dError):
    """The loss became NaN or infinite; the message names the step and the last good checkpoint."""


@dataclass
class TrainResult:
    """What a run produced: the checkpoint, the plot and the loss curves ([step, loss] pairs)."""

    checkpoint: Path
    plot: Path | None
    step: int
    train_curve: list[tuple[int, float]] = field(default_factory=list)
    val_curve: list[tuple[int, float]] = field(default_factory=list)
    config: Nr3dConfig | None = None


class _LossModule(nn.Module):
    """Wraps ``policy.loss`` as ``forward`` so DistributedDataParallel sees (and synchronises) the training call."""

    def __init__(self, policy: Nr3dPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return self.policy.loss(batch)


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def reset_lr_settings(opt: torch.optim.Optimizer, groups: Sequence[Mapping[str, Any]]) -> None:
    """After ``opt.load_state_dict`` (which brings back the saved run's lr, base_lr and weight_decay), put the
    current config's back: ``groups`` are ``policy.parameter_groups(train_cfg)`` with ``base_lr`` set, in the
    optimizer's group order. The schedule reads ``base_lr`` each step; ``lr`` is set from it then."""
    if len(opt.param_groups) != len(groups):
        raise CheckpointError(
            f"the checkpoint's optimizer has {len(opt.param_groups)} parameter groups; this policy has {len(groups)}"
        )
    for g, new in zip(opt.param_groups, groups, strict=True):
        for key in ("lr", "base_lr", "weight_decay"):
            g[key] = new[key]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise ConfigError(f"--device {name!r} is invalid: expected cpu, cuda, cuda:N or auto")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name!r} was asked for but torch sees no CUDA device")
    return torch.device(name)


def fit_config_to_dataset(
    cfg: Nr3dConfig,
    ds: LeRobotDataset,
    *,
    cameras_fixed: bool = False,
    fov_deg: float | None = None,
    intrinsics_mode: str | None = None,
) -> Nr3dConfig:
    """``cfg`` with the dataset's interface: cameras, state/action names and kinds, fps.

    ``cameras_fixed``: the config names its cameras on purpose (a config file or a checkpoint being resumed);
    then they must be the dataset's (DatasetError quoting both lists) and the config's order is kept.
    """
    p = cfg.policy
    check_cameras(p, ds, cameras_fixed)
    cameras = p.cameras if cameras_fixed else ds.cameras
    kinds = ds.action_kinds
    if kinds is None:  # datasets from elsewhere: keep the config's kinds if they fit, else all continuous
        kinds = (
            p.action_kinds
            if len(p.action_kinds) == len(ds.action_names)
            else ("continuous",) * len(ds.action_names)
        )
    changes: dict[str, Any] = {
        "cameras": tuple(cameras),
        "state_names": tuple(ds.state_names),
        "action_names": tuple(ds.action_names),
        "action_kinds": tuple(kinds),
        "fps": float(ds.fps),
    }
    if fov_deg is not None:
        changes["fov_deg"] = float(fov_deg)
    if intrinsics_mode is not None:
        changes["intrinsics"] = intrinsics_mode
    pol = dataclasses.replace(p, **changes)
    resolve_intrinsics_mode(pol, ds.intrinsics is not None)  # raises ConfigError with the two ways out
    return dataclasses.replace(cfg, policy=pol)


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Held-out validation episodes (at least one when there are two or more and val_fraction > 0)."""
    order = torch.randperm(n_episodes, generator=torch.Generator().manual_seed(seed)).tolist()
    n_val = (
        0
        if n_episodes < 2 or val_fraction <= 0
        else min(n_episodes - 1, max(1, round(val_fraction * n_episodes)))
    )
    return sorted(order[n_val:]), sorted(order[:n_val])


def resumed_split(recipe: Any, n_episodes: int, where: str) -> tuple[list[int], list[int]] | None:
    """The train/validation episodes a checkpoint's run used (``extra["recipe"]``), or None when it records none.

    A resumed run keeps them whatever its seed or ``val_fraction`` now say: a new split would put training
    episodes into validation. DatasetError when the dataset's episode count is not the recorded one (a grown or
    different dataset); CheckpointError when the record is malformed.
    """
    if not isinstance(recipe, dict) or "train_episodes" not in recipe:
        return None
    tr, va, saved_n = recipe.get("train_episodes"), recipe.get("val_episodes", []), recipe.get("episodes")

    def ints(x: Any) -> bool:
        return isinstance(x, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in x)

    if not (ints(tr) and ints(va) and tr and isinstance(saved_n, int)):
        raise CheckpointError(
            f"{where}: extra['recipe'] holds a malformed split (train_episodes {tr!r}, val_episodes {va!r},"
            f" episodes {saved_n!r}); expected lists of episode indices and the episode count"
        )
    if saved_n != n_episodes:
        raise DatasetError(
            f"resuming {where}: its run split a dataset of {saved_n} episodes into training {tr} and validation"
            f" {va}, but this dataset has {n_episodes}; resume on the dataset it was trained on (a grown one"
            " would change which episodes are held out), or start a new run"
        )
    if set(tr) & set(va) or not all(0 <= i < n_episodes for i in (*tr, *va)):
        raise CheckpointError(
            f"{where}: extra['recipe'] splits {n_episodes} episodes into training {tr} and validation {va};"
            f" expected disjoint indices in 0..{n_episodes - 1}"
        )
    return sorted(tr), sorted(va)


def resume_seeds(seed: int, rank: int, step: int) -> dict[str, int]:
    """Seeds for a non-zero rank's random streams (sampler, augmentation, torch) when a run resumes at ``step``.

    A checkpoint holds rank 0's RNG states only; giving those to every rank would make them draw the same
    batches and crops. Each other rank re-derives its own from (seed, rank, step): different across ranks and
    resumes, the same for the same resume. Rank 0 restores the saved states (single-process runs are unchanged).
    """
    words = np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(3, dtype=np.uint64)
    sampler, augment, torch_seed = (int(w) & (2**63 - 1) for w in words)
    return {"sampler": sampler, "augment": augment, "torch": torch_seed}


def restore_rng(
    saved: Mapping[str, Any],
    *,
    rank: int,
    seed: int,
    step: int,
    sampler: torch.Generator,
    augment: torch.Generator,
    device: torch.device,
    where: str = "checkpoint",
) -> None:
    """Put a resumed run's random streams back: rank 0 from the checkpoint's ``extra["rng"]``, every other rank
    from ``resume_seeds(seed, rank, step)``."""
    if rank != 0:
        seeds = resume_seeds(seed, rank, step)
        sampler.manual_seed(seeds["sampler"])
        augment.manual_seed(seeds["augment"])
        torch.manual_seed(seeds["torch"])  # CPU and every CUDA device: dropout, CVAE and diffusion noise
        return
    try:
        if "torch" in saved:
            torch.set_rng_state(saved["torch"])
        if "sampler" in saved:
            sampler.set_state(saved["sampler"])
        if "augment" in saved:
            augment.set_state(saved["augment"])
        if "cuda" in saved and device.type == "cuda":
            torch.cuda.set_rng_state(saved["cuda"], device)
    except (TypeError, RuntimeError, ValueError) as e:
        raise CheckpointError(f"{where}: extra['rng'] holds an invalid RNG state: {e}") from e


@torch.no_grad()
def _ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
        pe.lerp_(pm.detach(), 1.0 - decay)
    for be, bm in zip(ema.buffers(), model.buffers(), strict=True):
        be.copy_(bm)


@torch.no_grad()
def evaluate(policy: Nr3dPolicy, data: BCDataset, batch_size: int, device: torch.device) -> float:
    """Mean loss over (up to MAX_VAL_BATCHES of) the samples in order, in eval mode."""
    was_training = policy.training
    policy.eval()
    losses, weights = [], []
    idx = torch.arange(len(data))
    n_batches = min(MAX_VAL_BATCHES, math.ceil(len(data) / batch_size))
    # spread the evaluated batches over the whole split instead of its first frames
    starts = np.linspace(0, max(0, len(data) - batch_size), n_batches).round().astype(int)
    # the loss draws random numbers (CVAE latent, diffusion noise): keep them off the training stream, so the
    # training curve does not depend on how often validation runs (and a resumed run matches an unbroken one)
    cuda = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(0)  # the same draws at every validation: comparable points on the curve
        for s in starts:
            ks = idx[s : s + batch_size]
            batch = {k: v.to(device) for k, v in data.batch(ks).items()}
            loss, _ = policy.loss(batch)
            losses.append(float(loss))
            weights.append(len(ks))
    policy.train(was_training)
    return float(np.average(losses, weights=weights))


def plot_curves(
    path: Path, train_curve: Sequence[tuple[int, float]], val_curve: Sequence[tuple[int, float]]
) -> Path:
    """Training and validation loss against step (log scale), written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if train_curve:
        s, v = zip(*train_curve, strict=True)
        ax.plot(s, v, lw=0.8, alpha=0.5, label="train (per step)")
        if len(v) >= 20:  # a running mean makes the trend readable
            w = max(5, len(v) // 50)
            ax.plot(
                s[w - 1 :], np.convolve(v, np.ones(w) / w, mode="valid"), lw=1.5, label=f"train (mean of {w})"
            )
    if val_curve:
        s, v = zip(*val_curve, strict=True)
        ax.plot(s, v, "o-", lw=1.5, label="validation (held-out episodes)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if all(v > 0 for _, v in [*train_curve, *val_curve]):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)
    return path


def plot_path_for(checkpoint: Path) -> Path:
    return checkpoint.with_name(checkpoint.stem + ".loss.png")


def best_path_for(checkpoint: Path) -> Path:
    """Where ``keep_best`` keeps the weights of the lowest validation loss: ``run.pt`` -> ``run.best.pt``."""
    return checkpoint.with_name(checkpoint.stem + ".best" + checkpoint.suffix)


def _dist_env() -> tuple[bool, int, int, int]:
    """(distributed, rank, world_size, local_rank) from torchrun's environment variables."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return (
            True,
            int(os.environ["RANK"]),
            int(os.environ["WORLD_SIZE"]),
            int(os.environ.get("LOCAL_RANK", 0)),
        )
    return False, 0, 1, 0


def _flush_denormals_while_training(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turns on flushing denormal floats for ``fn`` and back off after it: the setting is process-wide, and
    code that runs after an in-process training (tests, notebooks) must see IEEE floats again."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        # denormals make CPU kernels ~100x slower when weights or activations get tiny; flushing them to zero
        # changes no result a policy cares about
        torch.set_flush_denormal(True)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_flush_denormal(False)

    return wrapper


def check_out_path(out: Path, keep_best: bool = False) -> None:
    """ConfigError, before the dataset is decoded, when the checkpoint (or the loss plot or best weights beside
    it) could not be written: an hour of training must not end in a failed first save."""
    for p in (out, plot_path_for(out), *([best_path_for(out)] if keep_best else [])):
        if p.is_dir():
            raise ConfigError(
                f"--out {str(out)!r}: {str(p)!r} is a directory; expected the path of a checkpoint file"
            )
    problem = dir_write_problem(out.parent)
    if problem is not None:
        raise ConfigError(
            f"--out {str(out)!r}: its directory {str(out.parent)!r} {problem}; expected a directory to write the"
            " checkpoint into"
        )


@_flush_denormals_while_training
def train(
    dataset: str | os.PathLike[str],
    cfg: Nr3dConfig | None,
    out: str | os.PathLike[str],
    *,
    overrides: Mapping[str, Any] | None = None,
    device: str = "auto",
    resume: str | os.PathLike[str] | bool | None = None,
    fov_deg: float | None = None,
    intrinsics_mode: str | None = None,
    cameras_fixed: bool = False,
    augment: bool | None = None,
    stop_after: int | None = None,
    keep_best: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train ``cfg`` on the LeRobot v3 dataset at ``dataset``, writing the checkpoint ``out`` and its loss plot.

    ``overrides``: config fields to change (``apply_overrides``), applied to ``cfg`` or, when resuming, to the
    checkpoint's config (training fields only: the architecture is the checkpoint's).
    ``resume``: True continues from ``out``, a path from that checkpoint: its config and weights, the optimizer,
    the RNG state, the loss history, the train/validation split and the augmentation setting are restored;
    ``cfg`` is ignored (pass None). Training overrides (lr, lr_backbone, weight_decay, steps, ...) take effect.
    ``augment``: random crops; None means off for a new run and the checkpoint's setting when resuming.
    ``stop_after``: stop (and checkpoint) at that step while keeping the schedule of ``cfg.train.steps``, so a
    run split into pieces with ``resume`` follows the same curve as one uninterrupted run.
    ``keep_best``: also keep the weights of the lowest validation loss so far in ``best_path_for(out)`` (a
    checkpoint like ``out`` at the step that reached it, without the optimizer state: it is for export, not to
    resume from). Written at each validation that improves on every earlier one, a resumed run's included.
    """
    out = Path(out)
    check_out_path(out, keep_best)
    distributed, rank, world, local_rank = _dist_env()

    def say(msg: str) -> None:
        if rank == 0:
            (log or (lambda m: print(f"nr3d-train: {m}", file=sys.stderr)))(msg)

    if distributed:
        import torch.distributed as dist

        backend = "nccl" if device != "cpu" and torch.cuda.is_available() else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        if backend == "nccl":
            device = f"cuda:{local_rank}"
    dev = resolve_device(device)

    ds = LeRobotDataset(dataset)
    loaded = None
    if resume:
        src = out if resume is True else Path(resume)
        loaded = load_checkpoint(src, map_location="cpu")
        cfg = apply_overrides(loaded.config, **(overrides or {}))
        if cfg.policy != loaded.config.policy:
            raise ConfigError(
                f"cannot change policy settings when resuming {str(src)!r}; only training settings"
            )
        cameras_fixed = True
        say(f"resuming from {str(src)!r} at step {loaded.step}")
    elif cfg is None:
        raise ConfigError("train: a config is required unless resuming")
    elif overrides:
        cfg = apply_overrides(cfg, **overrides)
    cfg = fit_config_to_dataset(
        cfg, ds, cameras_fixed=cameras_fixed, fov_deg=fov_deg, intrinsics_mode=intrinsics_mode
    )
    if loaded is not None and cfg.policy != loaded.config.policy:
        changed = sorted(
            k
            for k, v in dataclasses.asdict(cfg.policy).items()
            if v != dataclasses.asdict(loaded.config.policy)[k]
        )
        raise ConfigError(
            f"resuming: the dataset or flags change the checkpoint's policy settings {changed};"
            " resume on the same dataset without --fov / --intrinsics"
        )
    # depth pretraining happens before a new run's first step only: asked for on a resume (flag, --set or
    # overrides) it is refused, since skipping it silently would mislead
    asked = [v for k, v in (overrides or {}).items() if k.rsplit(".", 1)[-1] == "depth_pretrain_steps" and v]
    if loaded is not None and asked:
        raise ConfigError(
            f"--depth-pretrain-steps {asked[0]} cannot be combined with --resume: the depth net is pretrained"
            " once, before the first training step of a new run"
        )
    pcfg, tcfg = cfg.policy, cfg.train
    if tcfg.freeze_depth_net and not pcfg.uses_3d:
        raise ConfigError(
            "train.freeze_depth_net keeps the depth net's weights fixed, but policy.fusion = 'none' (the 2D-only"
            " baseline) builds no depth net; drop freeze_depth_net or choose a fusion with a 3D branch"
        )
    if loaded is None:  # a new run loads these after decoding the dataset: a missing one is said at once
        for key, path in (("pretrained", pcfg.pretrained), ("depth_model_path", pcfg.depth_model_path)):
            if path is not None and not Path(path).exists():
                raise ConfigError(
                    f"policy.{key} {path!r} does not exist; expected a local file or directory (weights are"
                    " never downloaded)"
                )
    if loaded is not None and tcfg.freeze_depth_net != loaded.config.train.freeze_depth_net:
        raise ConfigError(
            f"resuming: train.freeze_depth_net was {loaded.config.train.freeze_depth_net} for this run and is"
            f" {tcfg.freeze_depth_net} now; the optimizer's parameter groups would not match the saved state, so"
            " resume with the run's own setting (or start a new run)"
        )
    if tcfg.depth_pretrain_steps and loaded is None and not pcfg.uses_3d:
        raise ConfigError(
            f"--depth-pretrain-steps {tcfg.depth_pretrain_steps} pretrains the depth net, but policy.fusion ="
            " 'none' (the 2D-only baseline) builds no depth net; drop --depth-pretrain-steps or choose a fusion"
            " with a 3D branch (--set fusion=add)"
        )

    intr = ds.intrinsics
    if intr is not None:
        source = "dataset"
        if fov_deg is not None:
            say(
                f"the dataset stores camera intrinsics; --fov {fov_deg} is used only as the implicit-mode prior"
            )
    else:
        # implicit mode ignores them, but the batch keeps one format: a centred pinhole from the prior
        intr, source = dataset_intrinsics(ds, pcfg.implicit_fov_deg if pcfg.fov_deg is None else pcfg.fov_deg)
        if pcfg.intrinsics == "implicit":
            say(
                f"the dataset has no camera intrinsics: implicit mode, focal length learned from a {pcfg.implicit_fov_deg}° prior"
            )
        else:
            say(
                f"the dataset has no camera intrinsics: using a centred pinhole with a {pcfg.fov_deg}° field of view"
            )

    torch.manual_seed(tcfg.seed)
    saved_split = None
    if loaded is not None:
        recipe = loaded.extra.get("recipe")
        saved_split = resumed_split(recipe, ds.num_episodes, f"checkpoint {str(src)!r}")
        saved_augment = recipe.get("augment") if isinstance(recipe, dict) else None
        if augment is None:
            augment = bool(saved_augment)
        elif saved_augment is not None and bool(saved_augment) != augment:
            say(
                f"augmentation {'on' if augment else 'off'} from here (the run so far had it {'on' if saved_augment else 'off'})"
            )
    augment = bool(augment)
    if saved_split is not None:
        train_eps, val_eps = saved_split
        old = loaded.config.train if loaded is not None else tcfg
        if (old.seed, old.val_fraction) != (tcfg.seed, tcfg.val_fraction):
            say(
                f"keeping the checkpoint's split (training {train_eps}, validation {val_eps}): a new seed or"
                " val_fraction does not re-split a resumed run"
            )
    else:
        if loaded is not None:
            say("the checkpoint records no train/validation split: splitting the episodes again (seeded)")
        train_eps, val_eps = split_episodes(ds.num_episodes, tcfg.val_fraction, tcfg.seed)
    if not val_eps:
        say(f"only {ds.num_episodes} episode(s): no held-out validation episodes")
    h, w = pcfg.image_size
    t_dec = time.perf_counter()
    say(
        f"decoding {ds.num_frames} frames x {len(pcfg.cameras)} camera(s) at {h}x{w}"
        f" ({ds.num_frames * len(pcfg.cameras) * h * w * 3 / 2**20:.0f} MiB, held once for training and validation)"
    )
    train_data = BCDataset(ds, pcfg, intr, train_eps, augment=augment, seed=tcfg.seed + rank)
    val_data = BCDataset(ds, pcfg, intr, val_eps) if val_eps else None
    if keep_best and val_data is None:
        raise ConfigError(
            "--keep-best needs validation episodes to pick the best weights by, and this run holds none out"
            f" (val_fraction {tcfg.val_fraction}, {ds.num_episodes} episode(s)); expected val_fraction > 0"
            " and two or more episodes"
        )
    say(f"decoded in {time.perf_counter() - t_dec:.1f} s")

    if loaded is not None:
        policy = loaded.policy
    else:
        policy = build_policy(pcfg, stats_to_torch(compute_stats(ds, train_eps)))
    policy = policy.to(dev).train()
    depth_losses: list[float] = []
    if tcfg.depth_pretrain_steps and loaded is None:
        from nr3d_export.depth_pretrain import pretrain_depth

        pairs = DepthPairs(ds, pcfg, train_eps, batch_size=tcfg.batch_size, seed=tcfg.seed)
        say(f"pretraining the depth net for {tcfg.depth_pretrain_steps} steps on {len(pairs)} RGB-D pairs")
        depth_losses = pretrain_depth(
            policy, pairs, tcfg.depth_pretrain_steps, tcfg.depth_pretrain_lr, device=dev
        )
        say(f"depth pretraining: scale-shift-invariant loss {depth_losses[0]:.4g} -> {depth_losses[-1]:.4g}")
        del pairs  # its resized depth maps are not needed for the rest of the run
        policy.train()
    if tcfg.freeze_depth_net:
        # the U-Net's GroupNorm keeps no running statistics: without a gradient nothing in it changes
        policy.depth_net.requires_grad_(False)
        if loaded is None and not tcfg.depth_pretrain_steps and pcfg.depth_model == "unet":
            say(
                "freeze_depth_net without --depth-pretrain-steps: the depth net keeps its random initial weights"
            )
    ema = copy.deepcopy(policy).eval() if tcfg.ema_decay > 0 else None
    groups = policy.parameter_groups(tcfg)  # no decay on norms/biases/embeddings; backbone at lr_backbone
    for g in groups:
        g["base_lr"] = g["lr"]  # the schedule scales every group from its own peak
    opt = torch.optim.AdamW(groups)
    sampler = torch.Generator().manual_seed(tcfg.seed * 1000 + rank)
    step = 0
    train_curve: list[tuple[int, float]] = []
    val_curve: list[tuple[int, float]] = []
    if loaded is not None:
        step = loaded.step
        extra = loaded.extra or {}
        where = f"checkpoint {str(src)!r}"
        if loaded.optimizer_state is not None:
            try:
                opt.load_state_dict(loaded.optimizer_state)
            except (ValueError, KeyError, TypeError, RuntimeError) as e:
                raise CheckpointError(
                    f"{where}: its optimizer state does not fit this policy's parameter groups: {e}"
                ) from e
            reset_lr_settings(opt, groups)
        try:
            # the checkpoint's policy holds the EMA weights, train_weights the raw ones: go on from the raw ones
            # also when EMA is now off (the optimizer state belongs to them, not to the average)
            if "train_weights" in extra:
                if ema is not None:
                    ema.load_state_dict(policy.state_dict())
                policy.load_state_dict(extra["train_weights"])
            hist = extra.get("history", {})
            train_curve = [(int(s), float(v)) for s, v in hist.get("train", [])]
            val_curve = [(int(s), float(v)) for s, v in hist.get("val", [])]
        except (TypeError, ValueError, AttributeError, RuntimeError) as e:
            raise CheckpointError(
                f"{where}: extra['train_weights'] or extra['history'] is malformed: {e}"
            ) from e
        rng = extra.get("rng", {})
        if not isinstance(rng, dict):
            raise CheckpointError(
                f"{where}: extra['rng'] is a {type(rng).__name__}; expected a dict of RNG states"
            )
        restore_rng(
            rng,
            rank=rank,
            seed=tcfg.seed,
            step=step,
            sampler=sampler,
            augment=train_data._gen,
            device=dev,
            where=where,
        )
    end = tcfg.steps if stop_after is None else min(int(stop_after), tcfg.steps)
    if step >= end:
        raise ConfigError(f"the checkpoint is at step {step}; --steps {tcfg.steps} leaves nothing to train")
    if not cameras_fixed:
        say(
            f"cameras {list(pcfg.cameras)}, state {len(pcfg.state_names)}, actions {len(pcfg.action_names)} from the dataset"
        )
    say(
        f"{len(train_data)} training samples from {len(train_eps)} episodes, {0 if val_data is None else len(val_data)}"
        f" validation samples; device {dev}{f', {world} processes' if distributed else ''}"
    )

    model: nn.Module = _LossModule(policy)
    if distributed:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)

    last_good: tuple[Path, int] | None = None

    def last_good_text() -> str:
        if last_good is None:
            return "no checkpoint was written yet"
        return f"last good checkpoint: {str(last_good[0])!r} (step {last_good[1]})"

    best_val = min((v for _, v in val_curve), default=float("inf"))  # a resumed run's earlier validations

    def check_finite(at: int) -> None:
        # a finite loss can still give non-finite gradients (and Adam then NaN weights): never overwrite the
        # last good checkpoint with them
        bad = nonfinite_weights(policy)
        if bad:
            raise TrainingDiverged(
                f"weights became NaN or infinite by step {at} ({bad[:3]}); {last_good_text()}."
                " Lower --lr or check the data"
            )

    def recipe() -> dict[str, Any]:
        return {
            "dataset": str(Path(dataset).resolve()),
            "episodes": ds.num_episodes,
            "train_episodes": train_eps,
            "val_episodes": val_eps,
            "intrinsics_source": source,
            # camera -> the 3x3 the policy trained with, at its input size (before augmentation crops):
            # the exporter makes it the service's default for clients that send none
            "intrinsics": {c: train_data.intrinsics[i].tolist() for i, c in enumerate(pcfg.cameras)},
            "world_size": world,
            "augment": augment,
            "depth_pretrain_loss": [depth_losses[0], depth_losses[-1]] if depth_losses else None,
            "optimizer": "AdamW",
            "schedule": f"linear warm-up {tcfg.warmup_steps} steps, cosine to 0 at {tcfg.steps}",
        }

    def history() -> dict[str, list[list[float]]]:
        return {"train": [list(x) for x in train_curve], "val": [list(x) for x in val_curve]}

    def save_best(at: int, value: float) -> None:
        check_finite(at)
        extra = {"history": history(), "recipe": recipe(), "best": {"step": at, "validation": value}}
        save_checkpoint(best_path_for(out), ema or policy, cfg, step=at, extra=extra)

    def checkpoint(at: int) -> None:
        nonlocal last_good
        if rank != 0:
            return
        check_finite(at)
        rng = {
            "torch": torch.get_rng_state(),
            "sampler": sampler.get_state(),
            "augment": train_data._gen.get_state(),
        }
        if dev.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(dev)
        extra: dict[str, Any] = {"rng": rng, "history": history(), "recipe": recipe()}
        saved = policy
        if ema is not None:  # export the EMA weights; keep the raw ones to resume training
            extra["train_weights"] = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
            saved = ema
        save_checkpoint(out, saved, cfg, step=at, optimizer_state=opt.state_dict(), extra=extra)
        plot_curves(plot_path_for(out), train_curve, val_curve)
        last_good = (out, at)

    out.parent.mkdir(parents=True, exist_ok=True)
    bar = tqdm(
        total=tcfg.steps, initial=step, disable=not progress or rank != 0, desc="train", dynamic_ncols=True
    )
    try:
        while step < end:
            factor = lr_factor(step, tcfg.warmup_steps, tcfg.steps)
            for g in opt.param_groups:
                g["lr"] = g["base_lr"] * factor
            ks = torch.randint(len(train_data), (tcfg.batch_size,), generator=sampler)
            batch = {k: v.to(dev, non_blocking=True) for k, v in train_data.batch(ks).items()}
            loss, terms = model(batch)
            if not torch.isfinite(loss):
                raise TrainingDiverged(
                    f"loss became {float(loss.detach())} at step {step} (terms {terms}); {last_good_text()}."
                    " Lower --lr or check the data"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tcfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), tcfg.grad_clip)
            opt.step()
            if ema is not None:
                _ema_update(ema, policy, tcfg.ema_decay)
            step += 1
            train_curve.append((step, float(loss.detach())))
            bar.update(1)
            if step % tcfg.log_every == 0 or step == tcfg.steps:
                bar.set_postfix(loss=f"{train_curve[-1][1]:.4g}", lr=f"{opt.param_groups[0]['lr']:.2g}")
            if val_data is not None and rank == 0 and (step % tcfg.val_every == 0 or step == end):
                val_curve.append((step, evaluate(ema or policy, val_data, tcfg.batch_size, dev)))
                bar.write(f"step {step}: train {train_curve[-1][1]:.4g}, validation {val_curve[-1][1]:.4g}")
                if keep_best and val_curve[-1][1] < best_val:
                    best_val = val_curve[-1][1]
                    save_best(step, best_val)
            if step % tcfg.ckpt_every == 0 or step == end:
                checkpoint(step)
    finally:
        bar.close()
        if distributed:
            import torch.distributed as dist

            dist.barrier()
            dist.destroy_process_group()
    if rank == 0:
        say(f"wrote {str(out)!r} (step {step}) and {str(plot_path_for(out))!r}")
        if keep_best and best_path_for(out).is_file():
            say(f"lowest validation loss {best_val:.4g}: its weights are in {str(best_path_for(out))!r}")
    return TrainResult(out, plot_path_for(out) if rank == 0 else None, step, train_curve, val_curve, cfg)


# ---------------------------------------------------------------------------------------------------------------
# CLI


# fields that hold one file-system path: their value is taken whole, a comma in it included
PATH_FIELDS = ("pretrained", "depth_model_path")


def _parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` pairs; VALUE is JSON when it parses (numbers, lists, null), else a string; a,b -> list
    (not for the path fields, ``PATH_FIELDS``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r} is invalid: expected KEY=VALUE, e.g. --set image_size=[64,64]")
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
            if "," in raw and key.rsplit(".", 1)[-1] not in PATH_FIELDS:
                parts = [p.strip() for p in raw.split(",")]
                try:
                    val = [json.loads(p) for p in parts]
                except json.JSONDecodeError:
                    val = parts
        out[key] = val
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="nr3d-train", description="Train a NoReal3D policy by behaviour cloning on a LeRobot v3 dataset."
    )
    ap.add_argument("dataset", help="LeRobot v3.0 dataset directory")
    ap.add_argument(
        "--config",
        help="preset name (tiny, tiny_diffusion, resnet18_224, paper) or JSON file; default tiny."
        " Not with --resume, which keeps the checkpoint's config (training settings change with --set)",
    )
    ap.add_argument("--out", required=True, help="checkpoint path to write (the loss plot goes beside it)")
    ap.add_argument("--steps", type=int, help="total optimisation steps (with --resume: the new total)")
    ap.add_argument("--batch-size", type=int, help="samples per step (per process under torchrun)")
    ap.add_argument("--lr", type=float, help="peak learning rate")
    ap.add_argument("--seed", type=int, help="seed of initialisation, split, sampling and dropout")
    ap.add_argument("--val-every", type=int, help="steps between validation passes")
    ap.add_argument("--ckpt-every", type=int, help="steps between checkpoints")
    ap.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (GPU when there)")
    ap.add_argument(
        "--resume", nargs="?", const=True, default=None, metavar="CKPT", help="continue from --out or CKPT"
    )
    ap.add_argument(
        "--keep-best",
        action="store_true",
        help="also keep the weights of the lowest validation loss in OUT's stem + .best.pt (for export)",
    )
    ap.add_argument(
        "--fov", type=float, metavar="DEG", help="vertical field of view for datasets without intrinsics"
    )
    ap.add_argument(
        "--intrinsics", choices=("explicit", "implicit"), help="override the config's intrinsics mode"
    )
    ap.add_argument(
        "--depth-pretrain-steps", type=int, help="pretrain the depth net on the dataset's depth first"
    )
    ap.add_argument(
        "--augment",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="random crops (intrinsics moved with them); default off, with --resume the checkpoint's setting",
    )
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="any config field, repeatable"
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if not Path(args.dataset).is_dir():
            raise DatasetError(f"dataset directory {args.dataset!r} does not exist")
        flags = {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "seed": args.seed,
            "val_every": args.val_every,
            "ckpt_every": args.ckpt_every,
            "depth_pretrain_steps": args.depth_pretrain_steps,
        }
        overrides = {**_parse_set(args.set), **{k: v for k, v in flags.items() if v is not None}}
        cfg, cameras_fixed = None, False
        if args.resume:
            if args.config is not None:
                raise ConfigError(
                    "--config cannot be combined with --resume (the checkpoint holds the config)"
                )
        else:
            name = args.config or "tiny"
            cfg = get_config(name)
            if name.endswith(".json") or Path(name).is_file():
                d = json.loads(Path(name).read_text())
                cameras_fixed = isinstance(d.get("policy"), dict) and "cameras" in d["policy"]
            cameras_fixed = cameras_fixed or "cameras" in overrides or "policy.cameras" in overrides
        train(
            args.dataset,
            cfg,
            args.out,
            overrides=overrides,
            device=args.device,
            resume=args.resume,
            fov_deg=args.fov,
            intrinsics_mode=args.intrinsics,
            cameras_fixed=cameras_fixed,
            augment=args.augment,
            keep_best=args.keep_best,
            progress=not args.quiet,
        )
    except (ConfigError, DatasetError, CheckpointError) as e:
        print(f"nr3d-train: error: {e}", file=sys.stderr)
        return 2
    except TrainingDiverged as e:
        print(f"nr3d-train: stopped: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
