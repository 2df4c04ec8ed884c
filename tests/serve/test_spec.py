"""The policy spec and the intrinsics helpers shared by every room."""

from __future__ import annotations

import numpy as np
import pytest

from nr3d_serve.errors import ConfigError, InputError
from nr3d_serve.spec import (
    CameraSpec,
    PolicySpec,
    check_intrinsics,
    crop_intrinsics,
    intrinsics_from_fov,
    scale_intrinsics,
)

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def _spec(**kw) -> PolicySpec:
    base = dict(
        cameras=(CameraSpec("front", 96, 128), CameraSpec("side", 96, 128)),
        state_names=tuple(f"{j}.pos" for j in JOINTS),
        action_names=tuple(f"{j}.pos" for j in JOINTS),
        action_kinds=("continuous",) * 6,
        chunk_size=20,
        fps=30.0,
    )
    base.update(kw)
    return PolicySpec(**base)


def test_spec_json_round_trip_keeps_every_field() -> None:
    spec = _spec(head="diffusion", intrinsics_required=False, extra={"weights_sha256": "ab" * 32})
    back = PolicySpec.from_json(spec.to_json())
    assert back == spec
    assert back.extra == spec.extra
    assert back.camera_names == ("front", "side")
    assert (back.state_dim, back.action_dim) == (6, 6)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"cameras": ()}, "at least one camera"),
        ({"cameras": (CameraSpec("a", 8, 8), CameraSpec("a", 8, 8))}, "unique"),
        ({"cameras": (CameraSpec("a", 0, 8),)}, "non-positive size"),
        ({"cameras": (CameraSpec("a", 8, 0),)}, "non-positive size"),
        ({"action_kinds": ("continuous",) * 5}, "one kind per action dimension"),
        ({"action_names": (), "action_kinds": ()}, "one kind per action dimension"),
        ({"action_kinds": ("continuous",) * 5 + ("angle",)}, "'angle'"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"fps": float("nan")}, "fps"),
        ({"fps": float("inf")}, "fps"),
        ({"head": "mlp"}, "'mlp'"),
        # a multipart /v1/act could not carry a camera called like one of its other parts
        ({"cameras": (CameraSpec("state", 8, 8),)}, "camera name 'state' is reserved"),
        ({"cameras": (CameraSpec("a", 8, 8), CameraSpec("seq", 8, 8))}, "camera name 'seq' is reserved"),
    ],
)
def test_invalid_spec_is_refused_with_the_bad_value(kw: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        _spec(**kw)


def test_newer_spec_version_and_malformed_json_are_refused() -> None:
    d = _spec().to_dict()
    d["format_version"] = 99
    with pytest.raises(ConfigError, match="newer"):
        PolicySpec.from_dict(d)
    with pytest.raises(ConfigError, match="not valid JSON"):
        PolicySpec.from_json("{nope")
    d = _spec().to_dict()
    del d["chunk_size"]
    with pytest.raises(ConfigError, match="chunk_size"):
        PolicySpec.from_dict(d)


def test_intrinsics_from_fov_matches_the_pinhole_formula() -> None:
    k = intrinsics_from_fov(240, 320, 90.0)
    # tan(45°) = 1, so f = H / 2
    np.testing.assert_allclose(k, [[120, 0, 160], [0, 120, 120], [0, 0, 1]], atol=1e-4)
    with pytest.raises(ConfigError, match="field of view"):
        intrinsics_from_fov(240, 320, 0.0)


def _ray(k: np.ndarray, u: float, v: float) -> np.ndarray:
    return np.linalg.solve(k.astype(np.float64), np.array([u, v, 1.0]))


@pytest.mark.parametrize(
    ("at", "value", "needle"),
    [
        ((0, 0), 0.0, "focal lengths must be positive"),
        ((1, 1), -5.0, r"fy=-5\.0"),
        ((2, 0), 0.5, "last row must be"),
        ((2, 1), -0.5, "last row must be"),
        ((2, 2), 2.0, "last row must be"),
        ((0, 2), float("nan"), "NaN or infinite"),
        ((1, 2), 1e39, "beyond float32's range"),
    ],
)
def test_check_intrinsics_refuses_a_matrix_that_is_no_pinhole(
    at: tuple[int, int], value: float, needle: str
) -> None:
    k = intrinsics_from_fov(96, 128, 60.0).astype(np.float64)
    check_intrinsics(k, "intrinsics for camera 'front'")
    k[at] = value
    with pytest.raises(InputError, match=needle):
        check_intrinsics(k, "intrinsics for camera 'front'")


def test_a_pixels_ray_survives_resize_and_crop() -> None:
    k = intrinsics_from_fov(240, 320, 60.0)
    k[0, 2] += 3.0  # an off-centre principal point, as calibrated cameras have
    # Resize 320x240 -> 128x96: the point at continuous pixel coordinate (u, v) moves to (u*sx, v*sy).
    sx, sy = 128 / 320, 96 / 240
    ks = scale_intrinsics(k, sx, sy)
    np.testing.assert_allclose(_ray(ks, 200 * sx, 50 * sy), _ray(k, 200, 50), atol=1e-6)
    # Crop with origin (40, 30): old pixel (u, v) is new pixel (u - 40, v - 30).
    kc = crop_intrinsics(k, 40, 30)
    np.testing.assert_allclose(_ray(kc, 200 - 40, 50 - 30), _ray(k, 200, 50), atol=1e-6)
    # Batched matrices scale too, and the inputs are not modified.
    kb = np.stack([k, k])
    out = scale_intrinsics(kb, 0.5, 0.5)
    assert out.shape == (2, 3, 3) and out[1, 0, 0] == pytest.approx(k[0, 0] / 2)
    assert kb[0, 0, 0] == pytest.approx(k[0, 0])
