"""The pseudo point cloud generator: hand-computed back-projection, affine invariance, intrinsics under resize/crop."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from nr3d_export import pseudo_point_map
from nr3d_export.depth_pretrain import align_scale_shift, ssi_loss
from nr3d_export.model.pseudo_points import PAPER_DEPTH_RANGE, ImplicitIntrinsics, normalize_disparity

from nr3d_serve.spec import crop_intrinsics, intrinsics_from_fov, scale_intrinsics

torch.set_num_threads(1)


def _k(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]])


def test_hand_computed_2x2_paper_form() -> None:
    # disparity: top-left nearest (largest), bottom-right farthest (smallest)
    disp = torch.tensor([[[4.0, 3.0], [2.0, 0.0]]])  # (1, 2, 2)
    k = _k(2.0, 4.0, 1.0, 1.0)
    p = pseudo_point_map(disp, k, depth_range=PAPER_DEPTH_RANGE)  # (1, 3, 2, 2)
    # d_nor = disp / 4; d_r = 1 - d_nor = [[0, .25], [.5, 1]]
    z = torch.tensor([[0.0, 0.25], [0.5, 1.0]])
    u = torch.tensor([[0.5, 1.5], [0.5, 1.5]])  # pixel centres
    v = torch.tensor([[0.5, 0.5], [1.5, 1.5]])
    torch.testing.assert_close(p[0, 2], z)
    torch.testing.assert_close(p[0, 0], z * (u - 1.0) / 2.0)
    torch.testing.assert_close(p[0, 1], z * (v - 1.0) / 4.0)
    # the paper's form collapses the nearest pixel onto the optical axis
    assert p[0, 0, 0, 0] == 0 and p[0, 1, 0, 0] == 0


def test_depth_range_maps_nearest_to_near_and_keeps_rays() -> None:
    disp = torch.tensor([[[4.0, 3.0], [2.0, 0.0]]])
    k = _k(2.0, 2.0, 1.0, 1.0)
    p = pseudo_point_map(disp, k, depth_range=(0.25, 1.0))
    assert p[0, 2].min() == pytest.approx(0.25) and p[0, 2].max() == pytest.approx(1.0)
    # every point lies on its pixel's ray: X/Z = (u - cx)/fx, so the near pixel no longer collapses
    torch.testing.assert_close(p[0, 0] / p[0, 2], (torch.tensor([[0.5, 1.5], [0.5, 1.5]]) - 1.0) / 2.0)
    assert p[0, 0, 0, 0] != 0


@pytest.mark.parametrize("depth_range", [(0.0, 1.0), (0.25, 1.0)])
def test_affine_change_of_disparity_leaves_points_unchanged(depth_range: tuple[float, float]) -> None:
    g = torch.Generator().manual_seed(0)
    # float64 so that the check is of the math, not of float32 rounding of s·d + t
    disp = torch.rand(3, 1, 12, 16, generator=g, dtype=torch.float64)
    k = torch.from_numpy(intrinsics_from_fov(12, 16, 50.0)).double().expand(3, 3, 3)
    ref = pseudo_point_map(disp, k, depth_range)
    for s, t in [(2.5, 0.0), (0.01, 7.0), (1e3, -40.0)]:
        torch.testing.assert_close(pseudo_point_map(s * disp + t, k, depth_range), ref, atol=1e-9, rtol=1e-9)
    # and in float32 at ordinary scales
    d32, k32 = disp.float(), k.float()
    torch.testing.assert_close(
        pseudo_point_map(3.0 * d32 + 0.5, k32, depth_range), ref.float(), atol=1e-5, rtol=1e-5
    )
    # a negative scale flips near and far: not an admissible relative-disparity change
    assert not torch.allclose(pseudo_point_map(-disp, k, depth_range), ref)


def test_each_image_is_normalised_on_its_own_not_by_its_batch() -> None:
    """A batch gives every image the points it gets alone (batched inference = one by one)."""
    g = torch.Generator().manual_seed(0)
    disp = torch.rand(2, 1, 6, 8, generator=g) * torch.tensor([1.0, 50.0]).view(2, 1, 1, 1)
    k = torch.from_numpy(intrinsics_from_fov(6, 8, 50.0)).expand(2, 3, 3)
    both = pseudo_point_map(disp, k)
    for i in range(2):
        torch.testing.assert_close(both[i : i + 1], pseudo_point_map(disp[i : i + 1], k[i : i + 1]))
        assert both[i, 2].min() == pytest.approx(0.25) and both[i, 2].max() == pytest.approx(1.0)


def test_constant_disparity_gives_finite_points() -> None:
    disp = torch.full((2, 1, 8, 8), 3.0)
    k = torch.from_numpy(intrinsics_from_fov(8, 8, 45.0)).expand(2, 3, 3)
    p = pseudo_point_map(disp, k)
    assert torch.isfinite(p).all()
    torch.testing.assert_close(p[:, 2], torch.ones(2, 8, 8))  # everything at the far plane
    assert torch.isfinite(normalize_disparity(torch.zeros(1, 1, 4, 4))).all()


def test_pixel_centre_convention_matches_intrinsics_from_fov() -> None:
    h, w = 6, 8
    k = torch.from_numpy(intrinsics_from_fov(h, w, 60.0))[None]
    disp = torch.rand(1, 1, h, w)
    p = pseudo_point_map(disp, k)
    # symmetric about the image centre: mirrored columns have opposite X / Z
    ratio = p[0, 0] / p[0, 2]
    torch.testing.assert_close(ratio, -ratio.flip(-1))
    ratio_y = p[0, 1] / p[0, 2]
    torch.testing.assert_close(ratio_y, -ratio_y.flip(-2))


def _ray(k: np.ndarray, u: float, v: float) -> np.ndarray:
    return np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1]])


def test_intrinsics_under_resize_keep_each_pixels_ray() -> None:
    k = intrinsics_from_fov(240, 320, 45.0)
    k2 = scale_intrinsics(k, 0.5, 0.4)  # 320x240 -> 160x96
    rng = np.random.default_rng(0)
    for _ in range(20):
        j, i = rng.integers(0, 160), rng.integers(0, 96)
        # new pixel centre (j + 0.5) is the old continuous coordinate (j + 0.5) / sx
        old = _ray(k, (j + 0.5) / 0.5, (i + 0.5) / 0.4)
        np.testing.assert_allclose(_ray(k2, j + 0.5, i + 0.5), old, rtol=1e-5)
    # a 2x downscale: new pixel 0 covers old pixels 0 and 1, whose shared corner (1, 1) is its centre
    k3 = scale_intrinsics(k, 0.5, 0.5)
    np.testing.assert_allclose(_ray(k3, 0.5, 0.5), _ray(k, 1.0, 1.0), rtol=1e-6)


def test_intrinsics_under_crop_keep_each_pixels_ray() -> None:
    k = intrinsics_from_fov(240, 320, 45.0)
    kc = crop_intrinsics(k, 40.0, 30.0)  # new pixel (0, 0) is old pixel (40, 30)
    for u, v in [(0, 0), (10, 5), (199, 179)]:
        np.testing.assert_allclose(_ray(kc, u + 0.5, v + 0.5), _ray(k, u + 40.5, v + 30.5), rtol=1e-6)
    # and the point maps agree on the cropped window
    disp = torch.rand(1, 1, 240, 320)
    disp[..., 0, 0], disp[..., -1, -1] = 0.0, 1.0  # keep min/max outside and inside the crop identical
    disp[..., 30, 40], disp[..., 209, 279] = 0.0, 1.0
    full = pseudo_point_map(disp, torch.from_numpy(k)[None])
    crop = pseudo_point_map(disp[..., 30:210, 40:280], torch.from_numpy(kc)[None])
    torch.testing.assert_close(crop, full[..., 30:210, 40:280])


def test_implicit_intrinsics_start_at_fov_prior_and_learn() -> None:
    mod = ImplicitIntrinsics(2, (48, 64), 45.0)
    k = mod(torch.zeros(3))
    assert k.shape == (3, 2, 3, 3)
    np.testing.assert_allclose(k[0, 0].detach().numpy(), intrinsics_from_fov(48, 64, 45.0), rtol=1e-6)
    p = pseudo_point_map(torch.rand(3, 1, 48, 64), k[:, 0])
    p[:, 0].abs().sum().backward()
    assert mod.log_scale.grad is not None and mod.log_scale.grad[0] != 0
    # the learnt scale changes fx and fy together (square pixels), the principal point not at all
    with torch.no_grad():
        mod.log_scale[1] = 0.3
    k = mod(torch.zeros(1))[0, 1].detach()
    assert float(k[0, 0]) == pytest.approx(mod.f0 * np.exp(0.3)) and float(k[1, 1]) == float(k[0, 0])
    assert (float(k[0, 2]), float(k[1, 2])) == (32.0, 24.0)


@pytest.mark.parametrize(("s", "t"), [(1e-4, 0.1), (1e-3, 5.0), (0.1, 10.0)])
def test_ssi_loss_stays_zero_for_an_affine_copy_with_a_large_offset(s: float, t: float) -> None:
    """The depth-pretraining loss must ignore any scale and shift of the prediction, also in float32 when the
    offset dwarfs the spread (an untrained net's bias): the raw normal equations used to cancel and fit
    nonsense (loss 4 % to 200 % of the target's variance)."""
    g = torch.Generator().manual_seed(0)
    target = 1.0 / (0.3 + torch.rand(2, 96, 128, generator=g))  # disparity of 0.3-1.3 m
    pred = s * target + t
    variance = float(target.var(dim=(1, 2), unbiased=False).mean())
    assert float(ssi_loss(pred, target)) < 1e-6 * variance
    scale, shift = align_scale_shift(pred, target, torch.ones_like(target, dtype=torch.bool))
    torch.testing.assert_close(scale, torch.full((2,), 1.0 / s), rtol=1e-3, atol=0.0)
    torch.testing.assert_close(shift, torch.full((2,), -t / s), rtol=1e-3, atol=0.0)
    # a constant prediction still fits the mean target: the loss is the target's variance
    assert float(ssi_loss(torch.full_like(target, t), target)) == pytest.approx(variance, rel=1e-4)
