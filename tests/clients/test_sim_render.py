"""Cameras of the simulated arm: image sizes, orientation, exact pinhole intrinsics and metric depth."""

from __future__ import annotations

import numpy as np
import pytest
from nr3d_clients.sim.arm_model import CUBE_HALF
from nr3d_clients.sim.env import KochSim

from nr3d_serve.errors import ConfigError, InputError

H, W = 64, 80


@pytest.fixture(scope="module")
def sim():
    s = KochSim("touch_cube", image_size=(H, W))
    yield s
    s.close()


def _put_cube(sim: KochSim, x: float, y: float) -> np.ndarray:
    adr = sim.model.joint("cube_free").qposadr[0]
    sim.data.qpos[adr : adr + 7] = [x, y, CUBE_HALF, 1, 0, 0, 0]
    sim.set_joint_positions(np.array([1.8, 0, 0, 0, 0, 0]))  # swing the arm aside so the cube is in view
    return np.array([x, y, 2 * CUBE_HALF])  # centre of the cube's top face


def _project(sim: KochSim, cam: str, p: np.ndarray) -> tuple[float, float, float]:
    """Pixel (u, v) and z-depth of world point ``p`` using only the published intrinsics and the camera pose."""
    pos, rot = sim.camera_pose(cam)
    pc = rot.T @ (p - pos)  # camera frame: x right, y up, looking along -z
    z = -pc[2]
    k = sim.intrinsics(cam)
    u = k[0, 0] * pc[0] / z + k[0, 2]
    v = -k[1, 1] * pc[1] / z + k[1, 2]  # image rows grow downwards
    return u, v, z


def _red_mask(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 100) & (r > g + 70) & (r > b + 70)


def test_both_cameras_render_the_configured_size(sim):
    for cam in ("front", "top"):
        img = sim.render(cam)
        assert img.dtype == np.uint8 and img.shape == (H, W, 3)
        assert img.std() > 5  # a scene, not a blank buffer
        d = sim.render_depth(cam)
        assert d.dtype == np.float32 and d.shape == (H, W)
    assert sim.render("top", 48, 64).shape == (48, 64, 3)
    with pytest.raises(InputError, match="unknown camera"):
        sim.render("ceiling")


def test_an_explicit_render_size_is_checked_like_the_configured_one(sim):
    # Beyond the 960x1280 offscreen framebuffer, negative or fractional: a clear ConfigError, not MuJoCo's
    # ValueError / TypeError, and no intrinsics with a negative focal length for a size that cannot be rendered.
    for h, w in ((1000, 100), (100, 2000), (-5, 40), (4.5, 40)):
        for call in (sim.render, sim.render_depth, sim.intrinsics):
            with pytest.raises(
                ConfigError, match=r"image size must be HxW integers within 8\.\.960 x 8\.\.1280"
            ):
                call("front", h, w)
    assert sim.render("front", 960, 16).shape == (960, 16, 3)  # the limits themselves render


def test_intrinsics_follow_the_field_of_view():
    s = KochSim("touch_cube", image_size=(60, 100), fovy_deg=60.0)
    k = s.intrinsics("front")
    f = 60 / (2 * np.tan(np.radians(30.0)))
    np.testing.assert_allclose(k, [[f, 0, 50], [0, f, 30], [0, 0, 1]], rtol=1e-6)
    s.close()


def test_top_camera_sees_the_table_at_its_height(sim):
    _put_cube(sim, 0.05, 0.1)
    d = sim.render_depth("top")
    # The table top (z = 0) is a plane facing the camera 0.6 m above it: z-depth 0.6 m at every table pixel.
    for v, u in ((1, 1), (1, W - 2), (H - 2, W - 2)):
        assert d[v, u] == pytest.approx(0.60, abs=0.003)


@pytest.mark.parametrize("cam", ["top", "front"])
def test_a_known_point_renders_where_the_intrinsics_put_it(sim, cam):
    p = _put_cube(sim, -0.09, 0.05)  # off the image centre, so a flipped render would put it elsewhere
    u, v, z = _project(sim, cam, p)
    assert 0 <= u < W and 0 <= v < H and abs(u - W / 2) > 6 and abs(v - H / 2) > 6
    img = sim.render(cam)
    red = _red_mask(img)
    # The cube is red; the pixel the pinhole model predicts for its top face is red, and lies at that depth.
    assert red[int(v), int(u)], f"pixel ({u:.1f}, {v:.1f}) is {img[int(v), int(u)]}"
    assert not red[H - 1 - int(v), int(u)] and not red[int(v), W - 1 - int(u)]
    assert sim.render_depth(cam)[int(v), int(u)] == pytest.approx(z, abs=0.01)


@pytest.mark.parametrize("cam", ["top", "front"])
def test_an_object_to_the_cameras_right_appears_at_larger_u(sim, cam):
    _, rot = sim.camera_pose(cam)
    right = rot[:, 0]  # the camera's x axis in the world
    us = []
    for side in (-1.0, 1.0):
        xy = np.array([0.0, 0.12]) + side * 0.05 * right[:2] / np.linalg.norm(right[:2])
        _put_cube(sim, *xy)
        _, xs = np.nonzero(_red_mask(sim.render(cam)))
        assert len(xs) > 3
        us.append(xs.mean())
    assert us[1] > us[0] + 3


def test_every_depth_pixel_lands_on_the_scene_not_the_far_plane():
    s = KochSim("place_in_bin", image_size=(H, W), fovy_deg=70.0)
    for cam in s.camera_names:
        d = s.render_depth(cam)
        assert np.all(np.isfinite(d)) and d.min() > 0.05 and d.max() < 3.0, (cam, d.min(), d.max())
    s.close()
