"""Verification of an exported policy: the ONNX checker and parity of onnxruntime against the torch model.

Parity is measured in robot units. Binary dimensions are thresholded to {0, 1} inside the graph (p > 0.5), so an
fp32 rounding difference right at the threshold would flip one: they are compared before the threshold instead,
on a verification twin of the graph that emits the probability p (``unnormalize_actions(...,
binary_output="probability")``, the same weights). The thresholded graph must then agree with torch everywhere
except where torch's p lies within ``tol`` of 0.5.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

import numpy as np
import onnx
import onnxruntime as ort

from nr3d_serve.errors import ExportError

PARITY_TOL = 1e-4  # max abs action error in robot units, fp32 (the bound)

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

    @property
    def ok(self) -> bool:
        return bool(self.max_abs_error <= self.tol and self.binary_mismatches == 0)

    def to_dict(self) -> dict[str, float | int | str | bool]:
        return {**asdict(self), "ok": self.ok}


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


def parity(
    session: ort.InferenceSession,
    prob_session: ort.InferenceSession | None,
    torch_fn: Callable[[Feeds], tuple[np.ndarray, np.ndarray | None]],
    batches: Iterable[Feeds],
    action_kinds: tuple[str, ...],
    source: str,
    tol: float = PARITY_TOL,
) -> ParityReport:
    """Run every feed dict through the sessions and ``torch_fn`` (feeds -> thresholded actions, probability
    actions or None). ``prob_session`` is the probability twin (None when the policy has no binary dims)."""
    binary = np.array([k == "binary" for k in action_kinds])
    worst = total = 0.0
    count = n = mismatches = 0
    for feeds in batches:
        ref, ref_p = torch_fn(feeds)
        (got,) = session.run(["actions"], feeds)
        if got.shape != ref.shape:
            raise ExportError(f"onnxruntime gave actions of shape {got.shape}, torch {ref.shape}")
        if prob_session is not None and ref_p is not None:
            (got_p,) = prob_session.run(["actions"], feeds)
            err = np.abs(got_p.astype(np.float64) - ref_p.astype(np.float64))  # every dim, binary as p
            flips = np.abs(got[..., binary] - ref[..., binary]) > 0.5
            on_threshold = np.abs(ref_p[..., binary] - 0.5) <= tol
            mismatches += int((flips & ~on_threshold).sum())
        else:
            err = np.abs(got.astype(np.float64) - ref.astype(np.float64))
            mismatches += int((err[..., binary] > 0.5).sum())
            err = err[..., ~binary]
        if not np.isfinite(got).all():
            worst = float("inf")
        if err.size:
            worst = max(worst, float(err.max()))
            total += float(err.sum())
            count += err.size
        n += got.shape[0]
    if n == 0:
        raise ExportError(f"parity on {source}: no samples")
    return ParityReport(source, n, worst, total / max(count, 1), mismatches, tol)
