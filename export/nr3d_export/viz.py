"""``nr3d-viz``: the pseudo point cloud comparison of the paper's Figure 3, on a simulator frame or an RGB-D pair.

From one RGB image with its true metric depth z and exact intrinsics K it builds:

    gt                 back-projection of z with K (the paper's first equation, Sec. 3.1.1)
    naive              d_pred = s / z + t (the affine relation of relative depth to disparity), then depth
                       1 / d_pred back-projected: the "reciprocal of relative depth" of Figure 3(b)
    noreal3d_paper     ``pseudo_point_map(d_pred, K, (0, 1))``: normalise, invert, back-project (Eq. backproj)
    noreal3d_default   the same with the project's depth range (near, far) = (0.25, 1)

``--depth-net CKPT`` replaces d_pred with a trained policy's depth network output. Every pseudo cloud has an
arbitrary scale, so it is compared with gt after alignment:

    similarity   the best scale a and translation b of the points, min sum |a P + b - G|^2 (closed form);
                 this is the alignment the side-view figure uses, and the one that shows shape distortion
    depth        the best scale and shift of the depth, min sum (alpha Z + beta - z)^2, re-back-projected with K

plus the symmetric Chamfer distance after the similarity alignment and the Spearman rank correlation of depth.
Pixels without a surface (depth beyond ``--max-depth``, e.g. MuJoCo's far plane behind the table) stay in the
image the normalisation sees, as they would for the policy, but are left out of the clouds and the metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nr3d_export.fileio import StagedFiles, dir_write_problem
from nr3d_serve.errors import ConfigError, InputError, Nr3dError

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn, torch when a depth net runs
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .model.policy import Nr3dPolicy

CLOUD_NAMES: tuple[str, ...] = ("naive", "noreal3d_paper", "noreal3d_default")
METRIC_KEYS: tuple[str, ...] = (
    "valid_fraction",
    "similarity_scale",
    "similarity_median_m",
    "similarity_rms_m",
    "depth_aligned_median_m",
    "depth_aligned_rms_m",
    "chamfer_m",
    "spearman",
)
DEFAULT_SCALE = 0.5  # s of d_pred = s / z + t (1/m per 1/m); any s > 0 only rescales the naive cloud
DEFAULT_SHIFT = (
    1.0  # t (1/m): on the default frame (foreground disparity 1-2.9 1/m) it visibly flattens the cloud
)
MIN_POINTS = 16


# ------------------------------------------------------------------------------------------------- clouds


@dataclass(frozen=True)
class Clouds:
    """Every cloud as an (H, W, 3) map in the camera frame (x right, y down, z forward), metres for gt."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 true depth, metres
    mask: np.ndarray  # (H, W) bool: pixels with a surface (finite, 0 < z <= max_depth)
    intrinsics: np.ndarray  # (3, 3)
    gt: np.ndarray  # (H, W, 3)
    pseudo: dict[str, np.ndarray]  # name -> (H, W, 3); naive is NaN where d_pred <= 0
    prediction: np.ndarray  # (H, W) the relative disparity d_pred every pseudo cloud came from


def _true_disparity(depth: np.ndarray) -> np.ndarray:
    ok = np.isfinite(depth) & (depth > 0)
    return np.where(ok, 1.0 / np.where(ok, depth, 1.0), 0.0).astype(np.float64)  # holes: infinitely far


def affine_prediction(depth: np.ndarray, scale: float, shift: float) -> np.ndarray:
    """d_pred = s / z + t (paper Sec. 3.1.1): a relative disparity with a known scale and shift."""
    if not (np.isfinite(scale) and scale > 0):
        raise ConfigError(f"--scale must be a finite number > 0, got {scale!r}")
    if not np.isfinite(shift):
        raise ConfigError(f"--shift must be finite, got {shift!r}")
    return scale * _true_disparity(depth) + shift


def build_clouds(
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    prediction: np.ndarray,
    *,
    max_depth: float = 5.0,
    depth_range: tuple[float, float] | None = None,
) -> Clouds:
    """The ground-truth, naive and NoReal3D clouds of one frame. ``prediction`` is d_pred, (H, W)."""
    import torch

    from .model.pseudo_points import DEFAULT_DEPTH_RANGE, PAPER_DEPTH_RANGE, back_project, pseudo_point_map

    rgb, depth, intrinsics, prediction = _check_frame(rgb, depth, intrinsics, prediction)
    if not (np.isfinite(max_depth) and max_depth > 0):
        raise ConfigError(f"--max-depth must be a finite number > 0 (metres), got {max_depth!r}")
    mask = np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
    if int(mask.sum()) < MIN_POINTS:
        raise InputError(
            f"the depth map has {int(mask.sum())} pixels with 0 < depth <= {max_depth} m; expected at least"
            f" {MIN_POINTS} (is it in metres? raise --max-depth)"
        )
    k = torch.from_numpy(intrinsics.astype(np.float32)).unsqueeze(0)  # (1, 3, 3)

    def to_map(t: torch.Tensor) -> np.ndarray:
        return t[0].permute(1, 2, 0).numpy().astype(np.float64)  # (1, 3, H, W) -> (H, W, 3)

    z = torch.from_numpy(np.where(mask, depth, 0.0).astype(np.float32)).view(1, 1, *depth.shape)
    gt = to_map(back_project(z, k))
    with np.errstate(divide="ignore"):
        naive_depth = np.where(prediction > 0, 1.0 / np.where(prediction > 0, prediction, 1.0), np.nan)
    naive = to_map(back_project(torch.from_numpy(naive_depth.astype(np.float32)).view(1, 1, *depth.shape), k))
    disp = torch.from_numpy(prediction.astype(np.float32)).view(1, 1, *depth.shape)
    pseudo = {
        "naive": naive,
        "noreal3d_paper": to_map(pseudo_point_map(disp, k, PAPER_DEPTH_RANGE)),
        "noreal3d_default": to_map(pseudo_point_map(disp, k, depth_range or DEFAULT_DEPTH_RANGE)),
    }
    return Clouds(rgb, depth, mask, intrinsics, gt, pseudo, prediction)


def _check_frame(
    rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, prediction: np.ndarray
) -> tuple[np.ndarray, ...]:
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"the image must be uint8 (H, W, 3) RGB, got {rgb.dtype} {rgb.shape}")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"the depth map is {depth.shape}; expected (H, W) = {rgb.shape[:2]} like the image")
    if not np.issubdtype(depth.dtype, np.floating) and not np.issubdtype(depth.dtype, np.integer):
        raise InputError(f"the depth map must hold numbers (metres), got dtype {depth.dtype}")
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if (
        intrinsics.shape != (3, 3)
        or not np.all(np.isfinite(intrinsics))
        or min(intrinsics[0, 0], intrinsics[1, 1]) <= 0
    ):
        raise InputError(f"intrinsics must be a finite 3x3 matrix with fx, fy > 0, got {intrinsics.tolist()}")
    prediction = np.asarray(prediction, dtype=np.float64)
    if prediction.shape != depth.shape or not np.all(np.isfinite(prediction)):
        raise InputError(f"the predicted disparity must be finite {depth.shape}, got {prediction.shape}")
    return rgb, depth.astype(np.float64), intrinsics, prediction


# ------------------------------------------------------------------------------------------------- metrics


def similarity_align(p: np.ndarray, g: np.ndarray) -> tuple[float, np.ndarray]:
    """Scale a and translation b minimising sum |a p_i + b - g_i|^2 over (N, 3) correspondences."""
    pm, gm = p.mean(0), g.mean(0)
    pc, gc = p - pm, g - gm
    a = float((pc * gc).sum() / max((pc * pc).sum(), 1e-30))
    return a, gm - a * pm


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return 0.0
    return float(spearmanr(a, b).statistic)


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(0.5 * (da.mean() + db.mean()))


def cloud_errors(clouds: Clouds, name: str) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
    """Metrics of one pseudo cloud against gt; also its similarity-aligned (H, W, 3) map and (H, W) error map
    (NaN off the mask)."""
    p_map = clouds.pseudo[name]
    ok = clouds.mask & np.all(np.isfinite(p_map), axis=2)
    n_ok = int(ok.sum())
    if n_ok < MIN_POINTS:
        raise InputError(
            f"the {name} cloud has {n_ok} valid points (d_pred > 0 on {n_ok} of {int(clouds.mask.sum())}"
            f" surface pixels); expected at least {MIN_POINTS}: the --shift makes d_pred non-positive"
        )
    p, g = p_map[ok], clouds.gt[ok]
    a, b = similarity_align(p, g)
    aligned = a * p + b
    err = np.linalg.norm(aligned - g, axis=1)
    # depth alignment: alpha Z + beta against z, then back-project with the exact K (same rays as gt)
    z, zp = g[:, 2], p[:, 2]
    (alpha, beta), *_ = np.linalg.lstsq(np.stack([zp, np.ones_like(zp)], 1), z, rcond=None)
    ray = g / z[:, None]  # (N, 3) = ((u - cx) / fx, (v - cy) / fy, 1)
    err_d = np.linalg.norm(ray * (alpha * zp + beta)[:, None] - g, axis=1)
    metrics = {
        "valid_fraction": n_ok / int(clouds.mask.sum()),
        "similarity_scale": a,
        "similarity_median_m": float(np.median(err)),
        "similarity_rms_m": float(np.sqrt(np.mean(err**2))),
        "depth_aligned_median_m": float(np.median(err_d)),
        "depth_aligned_rms_m": float(np.sqrt(np.mean(err_d**2))),
        "chamfer_m": _chamfer(aligned, clouds.gt[clouds.mask]),
        "spearman": _spearman(zp, z),
    }
    aligned_map = np.full_like(p_map, np.nan)
    aligned_map[ok] = aligned
    err_map = np.full(ok.shape, np.nan)
    err_map[ok] = err
    return metrics, aligned_map, err_map


def shift_sweep(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    rgb: np.ndarray,
    scale: float,
    shifts: Sequence[float],
    max_depth: float,
    depth_range: tuple[float, float] | None = None,
) -> list[dict[str, float]]:
    """Similarity / depth-aligned RMS error of every pseudo cloud for d_pred = s / z + t at each t."""
    rows = []
    for t in shifts:
        c = build_clouds(
            rgb,
            depth,
            intrinsics,
            affine_prediction(depth, scale, t),
            max_depth=max_depth,
            depth_range=depth_range,
        )
        row: dict[str, float] = {"shift": float(t)}
        for name in CLOUD_NAMES:
            try:
                m, _, _ = cloud_errors(c, name)
            except InputError:  # d_pred <= 0 everywhere: no naive cloud at this t
                m = dict.fromkeys(METRIC_KEYS, float("nan"))
            row[f"{name}_similarity_rms_m"] = m["similarity_rms_m"]
            row[f"{name}_depth_aligned_rms_m"] = m["depth_aligned_rms_m"]
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------------------- files


def ply_bytes(points: np.ndarray, colors: np.ndarray, binary: bool = True) -> bytes:
    """A PLY file of (N, 3) float points with (N, 3) uint8 colours (binary little-endian or ASCII)."""
    points = np.asarray(points, dtype="<f4").reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (
        f"ply\nformat {fmt} 1.0\ncomment nr3d-viz pseudo point cloud\nelement vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode("ascii")
    if binary:
        rec = np.empty(len(points), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
        rec["p"], rec["c"] = points, colors
        return header + rec.tobytes()
    lines = (
        f"{x:.7g} {y:.7g} {z:.7g} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(points, colors, strict=True)
    )
    return header + ("\n".join(lines) + "\n").encode("ascii")


def read_ply(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read back a PLY written by ``ply_bytes``: (N, 3) float32 points, (N, 3) uint8 colours."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    if "format binary_little_endian 1.0" in header:
        rec = np.frombuffer(data[end:], dtype=[("p", "<f4", 3), ("c", "u1", 3)], count=n)
        return rec["p"].copy(), rec["c"].copy()
    rows = np.array([line.split() for line in data[end:].decode("ascii").splitlines()], dtype=np.float64)
    rows = rows.reshape(n, 6)
    return rows[:, :3].astype(np.float32), rows[:, 3:].astype(np.uint8)


def _figure_png(fig: Figure) -> bytes:
    import io

    import matplotlib.pyplot as plt

    try:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        return buf.getvalue()
    finally:
        plt.close(fig)


def _side_view(
    ax: Axes,
    pts: np.ndarray,
    col: np.ndarray,
    ref: np.ndarray | None,
    lims: tuple[tuple[float, float], tuple[float, float]],
    title: str,
) -> None:
    # side view: depth z to the right, height -y up (camera y points down the image)
    if ref is not None:
        ax.scatter(ref[:, 2], -ref[:, 1], s=1.0, c="0.85", linewidths=0, rasterized=True)
    ax.scatter(pts[:, 2], -pts[:, 1], s=1.5, c=col / 255.0, linewidths=0, rasterized=True)
    ax.set_xlim(*lims[0])
    ax.set_ylim(*lims[1])
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("z (m)", fontsize=8)
    ax.tick_params(labelsize=7)


def clouds_figure(clouds: Clouds, aligned: dict[str, np.ndarray], labels: dict[str, str]) -> Figure:
    """RGB image + gt + every aligned pseudo cloud from the side (grey: gt under each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = clouds.mask
    g, col = clouds.gt[m], clouds.rgb[m]
    lo, hi = g.min(0), g.max(0)
    pad = 0.1 * (hi - lo).max()
    lims = ((lo[2] - pad, hi[2] + pad), (-hi[1] - pad, -lo[1] + pad))
    fig, axes = plt.subplots(1, 2 + len(aligned), figsize=(3.2 * (2 + len(aligned)), 3.3))
    axes[0].imshow(clouds.rgb)
    axes[0].set_title("RGB", fontsize=9)
    axes[0].axis("off")
    _side_view(axes[1], g, col, None, lims, "ground truth")
    axes[1].set_ylabel("-y (m)", fontsize=8)
    for ax, (name, a) in zip(axes[2:], aligned.items(), strict=True):
        ok = m & np.all(np.isfinite(a), axis=2)
        _side_view(ax, a[ok], clouds.rgb[ok], g, lims, labels[name])
    fig.tight_layout()
    return fig


def errors_figure(
    err_maps: dict[str, np.ndarray], labels: dict[str, str], sweep: list[dict[str, float]], scale: float
) -> Figure:
    """Per-pixel point error after the similarity alignment, and RMS error against the shift t (both alignments)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(err_maps)
    fig, axes = plt.subplots(1, n + 2, figsize=(3.3 * (n + 2), 3.4), layout="constrained")
    vmax = max(float(np.nanpercentile(e, 99)) for e in err_maps.values()) or 1e-6
    for ax, (name, e) in zip(axes, err_maps.items(), strict=False):
        im = ax.imshow(e * 100.0, cmap="magma", vmin=0, vmax=vmax * 100.0)
        ax.set_title(f"{labels[name]}\npoint error (cm), similarity-aligned", fontsize=7)
        ax.axis("off")
    fig.colorbar(im, ax=axes[:n], shrink=0.7, location="bottom", label="cm")
    t = [r["shift"] for r in sweep]
    for ax, key, what in zip(axes[n:], ("similarity", "depth_aligned"), ("points", "depth"), strict=True):
        for name, style in zip(CLOUD_NAMES, ("o-", "s--", "^:"), strict=True):
            ax.plot(t, [100 * r[f"{name}_{key}_rms_m"] for r in sweep], style, ms=3, label=name)
        ax.axvline(0.0, color="0.7", lw=0.8)
        ax.set_xlabel(f"shift t (1/m) of d_pred = s/z + t, s = {scale:g}", fontsize=7)
        ax.set_title(f"RMS point error (cm), best scale+shift of {what}", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    return fig


# ------------------------------------------------------------------------------------------------- inputs


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size must be HxW, e.g. 96x128, got {text!r}") from None
    if not (8 <= h <= 960 and 8 <= w <= 1280):
        raise ConfigError(f"--size must be within 8..960 x 8..1280, got {text!r}")
    return h, w


def sim_frame(task: str, seed: int, camera: str, size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """RGB, metric z-depth and exact intrinsics of the simulator right after ``reset(task, seed)``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        from nr3d_clients.sim.env import KochSim
    except ImportError as e:  # the training install has no simulator (mujoco)
        raise ConfigError(
            f"rendering a simulator frame needs the simulator ({e}): pip install '.[sim]', or visualise a"
            " frame of your own with --image RGB.png --depth DEPTH.npy"
        ) from e

    sim = KochSim(task, image_size=size, seed=seed)
    try:
        return sim.render(camera), sim.render_depth(camera), sim.intrinsics(camera)
    finally:
        sim.close()


def file_frame(
    image: str, depth: str, size: tuple[int, int] | None, fov: float, intrinsics: str | None
) -> tuple[np.ndarray, ...]:
    """An image file and an (H, W) depth ``.npy`` in metres; intrinsics from ``fx,fy,cx,cy`` or a vertical FoV."""
    import cv2

    from nr3d_serve.spec import intrinsics_from_fov, scale_intrinsics

    for what, p in (("image", image), ("depth", depth)):
        if not Path(p).is_file():
            raise InputError(f"the {what} file {p!r} does not exist")
    bgr = cv2.imread(image, cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"cannot decode the image file {image!r} (expected PNG/JPEG)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    try:
        with open(depth, "rb") as f:
            magic = f.read(6)
        if magic != b"\x93NUMPY":  # a PNG/TIFF depth image, an .npz archive, a pickle, text...
            raise InputError(
                f"the depth file {depth!r} is not a .npy array; expected one (H, W) array of depth in metres"
                " saved with np.save (a 16-bit PNG in millimetres: np.save(path, png / 1000.0))"
            )
        z = np.load(depth, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"cannot read the depth file {depth!r} as a .npy array: {e}") from e
    if not (np.issubdtype(z.dtype, np.floating) or np.issubdtype(z.dtype, np.integer)):
        raise InputError(
            f"the depth file {depth!r} holds {z.dtype} values; expected depth in metres (floats)"
        )
    z = np.squeeze(z.astype(np.float32))
    if z.shape != rgb.shape[:2]:
        raise InputError(
            f"the depth map {depth!r} is {z.shape}; expected (H, W) = {rgb.shape[:2]} like {image!r}"
        )
    h0, w0 = rgb.shape[:2]
    if intrinsics is not None:
        try:
            fx, fy, cx, cy = (float(v) for v in intrinsics.split(","))
        except ValueError:
            raise ConfigError(f"--intrinsics must be fx,fy,cx,cy in pixels, got {intrinsics!r}") from None
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)
    else:
        if not (0 < fov < 180):
            raise ConfigError(f"--fov must be in (0, 180) degrees, got {fov!r}")
        k = intrinsics_from_fov(h0, w0, fov)
    if size is not None and size != (h0, w0):
        h, w = size
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        z = cv2.resize(
            z, (w, h), interpolation=cv2.INTER_NEAREST
        )  # never blend a surface with the background
        k = scale_intrinsics(k, w / w0, h / h0)
    return rgb, z, k


def policy_disparity(policy: Nr3dPolicy, rgb: np.ndarray) -> np.ndarray:
    """d_pred, (H, W) float64, of a loaded policy's depth net on ``rgb`` (H, W, 3) uint8, with the policy's own
    input normalisation; ConfigError for a policy without a depth net (fusion 'none')."""
    import torch

    net = policy.depth_net
    if net is None:
        raise ConfigError("this policy has fusion 'none': it has no depth net")
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).unsqueeze(0).float() / 255.0
    x = (x - policy.img_mean) / policy.img_std  # (1, 3, H, W)
    with torch.no_grad():
        return net(x)[0, 0].double().numpy()


def depth_net_prediction(checkpoint: str, rgb: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """d_pred of a trained checkpoint's depth net on ``rgb`` (H, W, 3) uint8, and the policy's depth range."""
    from .checkpoint import load_checkpoint

    ck = load_checkpoint(checkpoint)
    if ck.policy.depth_net is None:
        raise ConfigError(f"checkpoint {checkpoint!r} has fusion 'none': it has no depth net")
    return policy_disparity(ck.policy, rgb), tuple(float(v) for v in ck.config.policy.depth_range)


# ------------------------------------------------------------------------------------------------- CLI


def visualise(args: argparse.Namespace) -> dict:
    """Everything the CLI does; returns the printed summary. Files are written only after every check passed,
    and all together: a failure leaves none of them (and the old ones of an earlier run) in place."""
    problem = dir_write_problem(args.out)
    if problem is not None:
        raise ConfigError(f"--out {str(args.out)!r} {problem}; expected a directory to write the clouds into")
    size = parse_size(args.size) if args.size else None
    if args.image or args.depth:
        if not (args.image and args.depth):
            raise ConfigError(
                "--image and --depth go together (an RGB file and its (H, W) metric depth .npy)"
            )
        rgb, depth, k = file_frame(args.image, args.depth, size, args.fov, args.intrinsics)
        source = {"image": str(args.image), "depth": str(args.depth)}
    else:
        rgb, depth, k = sim_frame(args.task, args.seed, args.camera, size or (96, 128))
        source = {"task": args.task, "seed": args.seed, "camera": args.camera}
    depth_range = None
    if args.depth_net:
        prediction, depth_range = depth_net_prediction(args.depth_net, rgb)
        source["depth_net"] = str(args.depth_net)
    else:
        prediction = affine_prediction(depth, args.scale, args.shift)
    clouds = build_clouds(rgb, depth, k, prediction, max_depth=args.max_depth, depth_range=depth_range)
    labels = {
        "naive": "naive 1/d_pred"
        if args.depth_net
        else f"naive 1/(s/z + t), s={args.scale:g} t={args.shift:g}",
        "noreal3d_paper": "NoReal3D, range (0, 1)",
        "noreal3d_default": "NoReal3D, range ({:g}, {:g})".format(*(depth_range or (0.25, 1.0))),
    }
    metrics, aligned, err_maps = {}, {}, {}
    for name in CLOUD_NAMES:
        try:
            metrics[name], aligned[name], err_maps[name] = cloud_errors(clouds, name)
        except InputError as e:
            if not args.depth_net:  # the user's own s and t made d_pred <= 0 on (nearly) every surface
                raise ConfigError(f"--scale {args.scale:g} --shift {args.shift:g}: {e}") from e
            metrics[name] = {"omitted": str(e)}  # an untrained depth net may predict d_pred <= 0: no 1/d_pred
    zmax = float(depth[clouds.mask].max()) if clouds.mask.any() else 1.0
    # t from -0.9 min(s / z) (naive depths still positive on every surface) to 2 max(s / z), through 0
    lo, hi = args.scale / zmax, args.scale / float(depth[clouds.mask].min())
    shifts = np.concatenate([np.linspace(-0.9 * lo, 0.0, 4)[:-1], np.linspace(0.0, 2.0 * hi, 9)])
    sweep = shift_sweep(depth, k, rgb, args.scale, shifts, args.max_depth, depth_range)
    out = Path(args.out)
    binary = not args.ascii
    paths = {name: out / f"{name}.ply" for name in ("gt", *aligned)} | {
        "clouds_png": out / "clouds.png",
        "errors_png": out / "errors.png",
        "metrics_json": out / "metrics.json",
    }
    summary = {
        "source": source,
        "size": list(rgb.shape[:2]),
        "intrinsics": np.asarray(k, dtype=float).round(4).tolist(),
        "prediction": "depth_net" if args.depth_net else {"scale": args.scale, "shift": args.shift},
        "surface_pixels": int(clouds.mask.sum()),
        "gt_depth_m": [float(depth[clouds.mask].min()), zmax],
        "metrics": metrics,
        "shift_sweep": sweep,
        "files": {key: str(p) for key, p in paths.items()},
    }
    m = clouds.mask
    blobs = {"gt": ply_bytes(clouds.gt[m], rgb[m], binary)}
    for name in aligned:
        ok = m & np.all(np.isfinite(clouds.pseudo[name]), axis=2)
        blobs[name] = ply_bytes(clouds.pseudo[name][ok], rgb[ok], binary)
    blobs["clouds_png"] = _figure_png(clouds_figure(clouds, aligned, labels))
    blobs["errors_png"] = _figure_png(errors_figure(err_maps, labels, sweep, args.scale))
    blobs["metrics_json"] = (json.dumps(summary, indent=2) + "\n").encode()
    try:
        with StagedFiles() as staged:
            for key, blob in blobs.items():
                staged.add_file(paths[key], blob)
            # a cloud omitted this time: an older run's file would pass for this one's
            for name in CLOUD_NAMES:
                if name not in aligned:
                    staged.remove(out / f"{name}.ply")
            staged.commit()
    except OSError as e:
        raise ConfigError(f"cannot write the results into --out {str(out)!r}: {e}") from e
    return summary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nr3d-viz", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output directory (PLY clouds, PNG figures, metrics.json)")
    p.add_argument("--task", default="stack_cube", help="simulator task whose reset frame is rendered")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default="front")
    p.add_argument("--size", default=None, help="HxW (sim default 96x128; resizes --image/--depth)")
    p.add_argument("--image", default=None, help="RGB image file instead of a sim frame (with --depth)")
    p.add_argument("--depth", default=None, help="(H, W) .npy true depth in metres for --image")
    p.add_argument(
        "--fov", type=float, default=45.0, help="vertical FoV (deg) for --image without --intrinsics"
    )
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy in pixels for --image")
    p.add_argument("--scale", type=float, default=DEFAULT_SCALE, help="s of d_pred = s / z + t")
    p.add_argument("--shift", type=float, default=DEFAULT_SHIFT, help="t (1/m) of d_pred = s / z + t")
    p.add_argument("--depth-net", default=None, help="checkpoint whose depth net predicts d_pred instead")
    p.add_argument(
        "--max-depth", type=float, default=5.0, help="pixels farther than this (m) have no surface"
    )
    p.add_argument("--ascii", action="store_true", help="ASCII PLY (default binary little-endian)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        summary = visualise(args)
    except Nr3dError as e:
        print(f"nr3d-viz: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"files": summary["files"], "metrics": summary["metrics"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
