"""Verification of an exported policy: the ONNX checker and parity of onnxruntime against the torch model.

Parity is measured in robot units. Binary dimensions are thresholded to {0, 1} inside the graph (p > 0.5), so an
fp32 rounding difference right at the threshold would flip one: they are compared before the threshold instead,
on a verification twin of the graph that emits the probability p (``unnormalize_actions(...,
binary_output="probability")``, the same weights). The thresholded graph must then agree with torch everywhere
except where torch's p lies within ``tol`` of 0.5.

The bound is ``tol`` in robot units for a dimension whose normalisation scale (``action_scale``: the std for ACT,
half the range for diffusion) is at most 1, and ``tol`` x that scale above it (``parity_scale``). The graph's
rounding is relative to that scale (a = a_norm x scale + offset), so a dataset in degrees (std ~30-100) or
encoder ticks would fail a fixed 1e-4 with a correct export, while dims with a scale <= 1 (ACT on radians)
keep the plain 1e-4.

Diffusion heads: the DDIM sampler's first step estimates x_0 = (x_T - sqrt(1 - ab_T) eps) / sqrt(ab_T) with
ab_T = 2.4e-7 at the squared-cosine schedule's last training step, so on every entry whose estimate is not clipped
it multiplies the noise prediction's fp32 rounding by about 2,000. Two correct fp32 implementations (torch's
kernels and onnxruntime's, or one library on two CPUs) then differ by far more than 1e-4 there. So the check
measures that amplification on the torch model itself: it runs torch's sampler again with the ``noise`` input
nudged by ``NUDGE`` (a few fp32 ulps, the size of the rounding differences between kernel libraries),
``NUDGE_DRAWS`` times, and lets each entry differ by ``tol`` plus ``SENSITIVITY_FACTOR`` times the largest change
a nudge made to it. An entry the sampler does not amplify keeps the plain ``tol``; a wrong export (other
weights, schedule or clip) still fails, because it moves entries far more than rounding does (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

import numpy as np
import onnx
import onnxruntime as ort

from nr3d_serve.errors import ExportError

PARITY_TOL = 1e-4  # max abs action error in robot units, fp32 (the bound), x max(1, scale) per dim
NUDGE = 1e-6  # added to each standard-normal noise entry times a standard normal draw: ~8 fp32 ulps at 1
NUDGE_DRAWS = 2
SENSITIVITY_FACTOR = 4.0

Feeds = dict[str, np.ndarray]


@dataclass(frozen=True)
class ParityReport:
    """How far onnxruntime's actions are from torch's on ``n_samples`` observations from ``source``."""

    source: str  # "random" or "dataset:<path>"
    n_samples: int
    max_abs_error: float  # robot units; binary dims compared as probabilities (before the threshold)
    mean_abs_error: float
    binary_mismatches: int  # thresholded binary entries that differ while torch's p is not within tol of 0.5
    tol: float = PARITY_TOL
    # diffusion: the largest change that nudging the noise by a few ulps made to torch's own actions (0 otherwise)
    sampler_sensitivity: float = 0.0
    violations: int = 0  # entries beyond tol + SENSITIVITY_FACTOR x their own sensitivity, or not finite
    # the largest error relative to its dimension's bound scale (what is compared with tol; = max_abs_error
    # when every dimension's scale is 1), and the largest of those scales
    max_scaled_error: float = 0.0
    max_tol_scale: float = 1.0

    @property
    def ok(self) -> bool:
        return bool(self.violations == 0 and self.binary_mismatches == 0 and np.isfinite(self.max_abs_error))

    def to_dict(self) -> dict[str, float | int | str | bool]:
        return {**asdict(self), "ok": self.ok}


def parity_scale(action_scale: Iterable[float], action_kinds: tuple[str, ...]) -> np.ndarray:
    """Per action dimension, what ``tol`` is multiplied by: max(1, the dimension's normalisation scale) for
    continuous dims, 1 for binary (compared as probabilities) and quaternion dims (unit length)."""
    scale = np.asarray(list(action_scale), dtype=np.float64).reshape(-1)
    if scale.shape != (len(action_kinds),):
        raise ExportError(f"action_scale has {scale.size} entries for {len(action_kinds)} action dims")
    cont = np.array([k == "continuous" for k in action_kinds])
    return np.where(cont & np.isfinite(scale), np.maximum(1.0, np.abs(scale)), 1.0)


def check_model(model: onnx.ModelProto) -> None:
    """``onnx.checker.check_model(full_check=True)`` (strict shape inference included); ExportError on failure."""
    try:
        onnx.checker.check_model(model, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
        raise ExportError(f"the exported graph failed onnx.checker: {e}") from e


def make_session(
    model: onnx.ModelProto | bytes | str, threads: int = 1, spin: bool = True
) -> ort.InferenceSession:
    """A CPU session with ``threads`` intra-op threads; ``spin=False`` lets idle pool threads sleep instead of
    busy-waiting (much better on a CPU shared with other busy processes, slightly slower on an idle one)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else model
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def sampler_sensitivity(
    run: Callable[[Feeds], np.ndarray],
    feeds: Feeds,
    base: np.ndarray,
    rng: np.random.Generator,
    draws: int = NUDGE_DRAWS,
) -> np.ndarray:
    """Per entry, the largest change ``draws`` nudges of ``feeds["noise"]`` (``NUDGE`` x N(0, 1) each) make to
    ``run``'s output against ``base`` (its output on ``feeds``); zeros when the feeds carry no noise (ACT). A
    non-finite change counts as 0: it excuses nothing."""
    sens = np.zeros(np.shape(base))
    for _ in range(draws if "noise" in feeds else 0):
        noise = (feeds["noise"] + NUDGE * rng.standard_normal(feeds["noise"].shape)).astype(np.float32)
        moved = run({**feeds, "noise": noise})
        sens = np.maximum(sens, np.abs(np.asarray(moved, np.float64) - np.asarray(base, np.float64)))
    return np.where(np.isfinite(sens), sens, 0.0)


def parity(
    session: ort.InferenceSession,
    prob_session: ort.InferenceSession | None,
    torch_fn: Callable[[Feeds], tuple[np.ndarray, np.ndarray | None]],
    batches: Iterable[Feeds],
    action_kinds: tuple[str, ...],
    source: str,
    tol: float = PARITY_TOL,
    nudge_draws: int = NUDGE_DRAWS,
    tol_scale: np.ndarray | None = None,
) -> ParityReport:
    """Run every feed dict through the sessions and ``torch_fn`` (feeds -> thresholded actions, probability
    actions or None). ``prob_session`` is the probability twin (None when the policy has no binary dims). Feeds
    with ``noise`` (diffusion) are also run through ``torch_fn`` with the noise nudged, ``nudge_draws`` times,
    to measure how much the sampler amplifies rounding (module docstring). ``tol_scale`` (A,): per dimension,
    what ``tol`` is multiplied by (``parity_scale``; default 1 everywhere)."""
    binary = np.array([k == "binary" for k in action_kinds])
    scale = np.ones(len(action_kinds)) if tol_scale is None else np.asarray(tol_scale, dtype=np.float64)
    if scale.shape != binary.shape or not (np.isfinite(scale).all() and (scale >= 1).all()):
        raise ExportError(f"tol_scale must be {len(action_kinds)} finite numbers >= 1, got {scale!r}")
    worst = total = sens_max = worst_scaled = 0.0
    count = n = mismatches = violations = 0
    rng = np.random.default_rng(0)
    for feeds in batches:
        ref, ref_p = torch_fn(feeds)
        (got,) = session.run(["actions"], feeds)
        if got.shape != ref.shape:
            raise ExportError(f"onnxruntime gave actions of shape {got.shape}, torch {ref.shape}")
        use_p = prob_session is not None and ref_p is not None
        pick = 1 if use_p else 0  # binary dims compared as probabilities when there is a twin
        sens = sampler_sensitivity(
            lambda f, pick=pick: torch_fn(f)[pick], feeds, (ref_p if use_p else ref), rng, nudge_draws
        )
        allow = tol * scale + SENSITIVITY_FACTOR * sens
        dim_scale = np.broadcast_to(scale, np.shape(sens))
        if use_p:
            (got_p,) = prob_session.run(["actions"], feeds)
            err = np.abs(got_p.astype(np.float64) - ref_p.astype(np.float64))  # every dim, binary as p
            flips = np.abs(got[..., binary] - ref[..., binary]) > 0.5
            on_threshold = np.abs(ref_p[..., binary] - 0.5) <= allow[..., binary]
            mismatches += int((flips & ~on_threshold).sum())
        else:
            err = np.abs(got.astype(np.float64) - ref.astype(np.float64))
            mismatches += int((err[..., binary] > 0.5).sum())
            err, allow, sens = err[..., ~binary], allow[..., ~binary], sens[..., ~binary]
            dim_scale = dim_scale[..., ~binary]
        if not np.isfinite(got).all():
            worst = float("inf")
        err = np.where(np.isfinite(err), err, np.inf)
        violations += int((err > allow).sum())
        if err.size:
            worst = max(worst, float(err.max()))
            worst_scaled = max(worst_scaled, float((err / dim_scale).max()))
            total += float(err[np.isfinite(err)].sum())
            count += err.size
            sens_max = max(sens_max, float(sens.max()))
        n += got.shape[0]
    if n == 0:
        raise ExportError(f"parity on {source}: no samples")
    if not np.isfinite(worst):
        worst_scaled = float("inf")
    return ParityReport(
        source,
        n,
        worst,
        total / max(count, 1),
        mismatches,
        tol,
        sens_max,
        violations,
        worst_scaled,
        float(scale.max()),
    )
