"""nr3d-viz: the Figure 3 comparison (naive 1/d_pred vs normalised pseudo clouds) on sim frames and RGB-D files."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest
import torch
from nr3d_export import viz

from nr3d_serve.errors import ConfigError, InputError
from nr3d_serve.spec import intrinsics_from_fov

torch.set_num_threads(1)


def _parse_ply(path) -> tuple[np.ndarray, np.ndarray]:
    """An independent reader of the two PLY layouts (header lines, then struct records or text rows)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply"
    props = [line.split()[1:] for line in header if line.startswith("property")]
    assert props == [["float", c] for c in "xyz"] + [["uchar", c] for c in ("red", "green", "blue")]
    n = int(next(line for line in header if line.startswith("element vertex")).split()[2])
    if header[1] == "format binary_little_endian 1.0":
        assert len(data) - end == n * 15  # 3 float32 + 3 uint8, no padding
        rows = [struct.unpack_from("<fffBBB", data, end + 15 * i) for i in range(n)]
    else:
        assert header[1] == "format ascii 1.0"
        rows = [tuple(float(v) for v in line.split()) for line in data[end:].decode().splitlines()]
    arr = np.array(rows, dtype=np.float64).reshape(n, 6)
    return arr[:, :3], arr[:, 3:].astype(np.uint8)


def _scene(h: int = 48, w: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic RGB-D frame with known depth: a floor plane tilted away from the camera and a box on it."""
    k = intrinsics_from_fov(h, w, 50.0)
    v = np.arange(h)[:, None] + 0.5
    u = np.arange(w)[None, :] + 0.5
    # floor: z grows towards the image top (0.4 m at the bottom row to 1.2 m at the top)
    depth = np.broadcast_to(0.4 + 0.8 * (h - v) / h, (h, w)).astype(np.float32).copy()
    box = (np.abs(u - w / 2) < w / 6) & (np.abs(v - h / 2) < h / 6)
    depth[box] = 0.55  # a fronto-parallel face in front of the floor
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = (u * 255 / w).astype(np.uint8)
    rgb[..., 1] = (v * 255 / h).astype(np.uint8)
    rgb[box] = (200, 30, 30)
    return rgb, depth, k


def _metrics(scale: float, shift: float) -> dict[str, dict[str, float]]:
    rgb, depth, k = _scene()
    clouds = viz.build_clouds(rgb, depth, k, viz.affine_prediction(depth, scale, shift))
    return {name: viz.cloud_errors(clouds, name)[0] for name in viz.CLOUD_NAMES}


def test_normalised_cloud_is_shift_invariant_and_beats_the_naive_cloud_under_a_shift() -> None:
    exact = _metrics(1.0, 0.0)
    pos = _metrics(0.5, 1.0)  # the CLI's default distortion
    neg = _metrics(2.0, -1.5)  # d_pred stays > 0: min s / z = 2 / 1.2 = 1.67
    # affine invariance of the min-max normalisation (paper Sec. 3.1.1): the same cloud for every (s, t)
    for name in ("noreal3d_paper", "noreal3d_default"):
        for other in (pos, neg):
            for key in ("similarity_rms_m", "depth_aligned_rms_m", "chamfer_m"):
                assert other[name][key] == pytest.approx(exact[name][key], rel=1e-4, abs=1e-7)
    # t = 0: 1 / d_pred = z / s, the true cloud up to scale, so after alignment it is exact (float32 round-off)
    assert exact["naive"]["similarity_rms_m"] < 1e-6 and exact["naive"]["chamfer_m"] < 1e-6
    assert exact["naive"]["similarity_scale"] == pytest.approx(1.0, rel=1e-5)
    # ... and the normalised cloud is not: it is affine in disparity, a bent version of depth
    assert exact["noreal3d_default"]["similarity_rms_m"] > 1e-3
    # t != 0: the shift bends the naive cloud; the normalised default-range cloud is closer in both alignments
    for m in (pos, neg):
        assert m["noreal3d_default"]["similarity_rms_m"] < 0.7 * m["naive"]["similarity_rms_m"]
        assert m["noreal3d_default"]["chamfer_m"] < m["naive"]["chamfer_m"]
    assert neg["noreal3d_default"]["depth_aligned_rms_m"] < neg["naive"]["depth_aligned_rms_m"]
    # a positive t is nearly undone by a per-cloud depth scale+shift (1/(s/z+t) tends to affine in 1/z as t grows,
    # which is exactly the normalised cloud's depth), so there the naive cloud stays ahead
    assert pos["naive"]["depth_aligned_rms_m"] < pos["noreal3d_default"]["depth_aligned_rms_m"]
    # the depth order is kept by every cloud (all are monotone in z while d_pred > 0)
    for m in (exact, pos, neg):
        assert all(m[name]["spearman"] > 0.999 for name in viz.CLOUD_NAMES)


def test_similarity_alignment_recovers_scale_and_translation() -> None:
    g = np.random.default_rng(0).normal(size=(50, 3))
    a, b = viz.similarity_align((g - np.array([1.0, 2.0, 3.0])) / 4.0, g)
    assert a == pytest.approx(4.0) and b == pytest.approx([1.0, 2.0, 3.0])


def test_ply_round_trip_both_formats(tmp_path) -> None:
    pts = np.array([[0.0, -1.5, 2.25], [1e-3, 4.0, 0.5]], np.float32)
    col = np.array([[255, 0, 7], [1, 2, 3]], np.uint8)
    for binary in (True, False):
        path = tmp_path / f"c{int(binary)}.ply"
        path.write_bytes(viz.ply_bytes(pts, col, binary))
        p, c = _parse_ply(path)
        np.testing.assert_allclose(p, pts, rtol=1e-6)
        np.testing.assert_array_equal(c, col)
        p2, c2 = viz.read_ply(path)
        np.testing.assert_allclose(p2, pts, rtol=1e-6)
        np.testing.assert_array_equal(c2, col)


def test_without_the_simulator_the_sim_frame_is_a_clear_error(tmp_path) -> None:
    """A training install (no mujoco): the default sim frame says what to install or pass, no traceback."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['mujoco'] = None\n"  # as if MuJoCo were not installed
        "from nr3d_export.viz import main\n"
        f"sys.exit(main(['--out', {str(tmp_path / 'viz')!r}]))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "pip install '.[sim]'" in r.stderr and "--image RGB.png --depth DEPTH.npy" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "viz").exists()


def test_cli_on_a_sim_frame_writes_clouds_figures_and_metrics(tmp_path, capsys) -> None:
    out = tmp_path / "viz"
    rc = viz.main(
        ["--out", str(out), "--task", "stack_cube", "--seed", "1", "--camera", "front", "--size", "48x64"]
    )
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    files = printed["files"]
    assert set(files) == {"gt", *viz.CLOUD_NAMES, "clouds_png", "errors_png", "metrics_json"}
    assert sorted(p.name for p in out.iterdir()) == sorted(
        p.split("/")[-1] for p in files.values()
    )  # no temps
    rgb, depth, _ = viz.sim_frame("stack_cube", 1, "front", (48, 64))
    surface = (depth > 0) & (depth <= 5.0)
    # the sim's room (table and walls) bounds depth, so most pixels have a surface within 5 m
    assert surface.sum() > 0.5 * surface.size
    for name in ("gt", *viz.CLOUD_NAMES):
        pts, col = _parse_ply(out / f"{name}.ply")
        assert len(pts) == surface.sum() and np.all(np.isfinite(pts))
        np.testing.assert_array_equal(col, rgb[surface])  # row-major order of the surface pixels
    gt_pts, _ = _parse_ply(out / "gt.ply")
    np.testing.assert_allclose(gt_pts[:, 2], depth[surface], rtol=1e-6)  # z of the gt cloud is the true depth
    for png in ("clouds_png", "errors_png"):
        img = cv2.imread(files[png], cv2.IMREAD_COLOR)
        assert img is not None and img.ndim == 3 and img.shape[0] > 100 and img.std() > 5
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["metrics"] == printed["metrics"]
    for name in viz.CLOUD_NAMES:
        assert set(saved["metrics"][name]) == set(viz.METRIC_KEYS)
    assert saved["prediction"] == {"scale": viz.DEFAULT_SCALE, "shift": viz.DEFAULT_SHIFT}
    sweep = {round(r["shift"], 9): r for r in saved["shift_sweep"]}
    assert sweep[0.0]["naive_similarity_rms_m"] < 1e-6  # no shift: the naive cloud is exact up to scale
    m = saved["metrics"]
    assert m["noreal3d_default"]["similarity_rms_m"] < m["naive"]["similarity_rms_m"]


def test_cli_on_image_and_depth_files_and_ascii(tmp_path, capsys) -> None:
    rgb, depth, k = _scene()
    cv2.imwrite(str(tmp_path / "im.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.save(tmp_path / "d.npy", depth)
    intr = f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}"
    args = ["--image", str(tmp_path / "im.png"), "--depth", str(tmp_path / "d.npy"), "--intrinsics", intr]
    assert viz.main([*args, "--out", str(tmp_path / "o"), "--ascii", "--shift", "-1.5", "--scale", "2"]) == 0
    printed = json.loads(capsys.readouterr().out)
    pts, col = _parse_ply(tmp_path / "o" / "naive.ply")
    assert len(pts) == depth.size
    np.testing.assert_array_equal(col, rgb.reshape(-1, 3))
    # the same numbers as the library on the same scene
    assert printed["metrics"]["naive"]["similarity_rms_m"] == pytest.approx(
        _metrics(2.0, -1.5)["naive"]["similarity_rms_m"], rel=1e-6
    )


@pytest.mark.parametrize(
    ("extra", "error", "needle"),
    [
        (["--size", "4x4"], "ConfigError", "'4x4'"),
        (["--size", "48by64"], "ConfigError", "HxW"),
        (["--task", "juggle"], "ConfigError", "'juggle'"),
        (["--camera", "rear", "--size", "48x64"], "InputError", "'rear'"),
        (["--scale", "0", "--size", "48x64"], "ConfigError", "--scale"),
        (["--shift", "-100", "--size", "48x64"], "ConfigError", "--shift -100"),
        (["--image", "/nonexistent.png", "--depth", "/nonexistent.npy"], "InputError", "does not exist"),
        (["--image", "x.png"], "ConfigError", "go together"),
    ],
)
def test_bad_input_is_a_clear_error_and_writes_nothing(tmp_path, capsys, extra, error, needle) -> None:
    out = tmp_path / "o"
    assert viz.main(["--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert error in err and needle in err
    assert not out.exists()


def test_depth_file_of_the_wrong_shape_or_format_is_refused(tmp_path, capsys) -> None:
    rgb, depth, _ = _scene()
    cv2.imwrite(str(tmp_path / "im.png"), rgb)
    np.save(tmp_path / "d.npy", depth[:, :-1])
    np.save(tmp_path / "s.npy", np.array(["a"] * depth.size).reshape(depth.shape))
    np.savez(tmp_path / "d.npz", depth=depth)  # np.load gives an NpzFile, not an array
    cv2.imwrite(str(tmp_path / "mm.png"), (depth * 1000).astype(np.uint16))  # 16-bit depth PNG in mm
    for bad, needle in (
        ("d.npy", "(48, 63)"),
        ("s.npy", "expected depth in metres"),
        ("d.npz", "not a .npy array"),
        ("mm.png", "not a .npy array"),
    ):
        args = [
            "--image",
            str(tmp_path / "im.png"),
            "--depth",
            str(tmp_path / bad),
            "--out",
            str(tmp_path / "o"),
        ]
        assert viz.main(args) == 2
        err = capsys.readouterr().err
        assert "InputError" in err and needle in err and "pickle" not in err
    assert not (tmp_path / "o").exists()
    with pytest.raises(InputError, match="0 < depth"):
        viz.build_clouds(rgb, np.full(depth.shape, 80.0), intrinsics_from_fov(48, 64, 45.0), depth)
    with pytest.raises(ConfigError, match="max-depth"):
        viz.build_clouds(rgb, depth, intrinsics_from_fov(48, 64, 45.0), depth, max_depth=-1.0)


def _scene_files(tmp_path, rgb, depth) -> list[str]:
    """The scene as an image file and a depth .npy, and the nr3d-viz arguments that read them (out: o/)."""
    cv2.imwrite(str(tmp_path / "im.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.save(tmp_path / "d.npy", depth)
    return [
        "--image",
        str(tmp_path / "im.png"),
        "--depth",
        str(tmp_path / "d.npy"),
        "--out",
        str(tmp_path / "o"),
    ]


def test_depth_net_checkpoint_predicts_the_disparity(tmp_path, capsys) -> None:
    import dataclasses

    from nr3d_export import build_policy, get_config, save_checkpoint

    cfg = get_config("tiny")
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, depth_range=(0.5, 1.0)))
    torch.manual_seed(0)
    policy = build_policy(cfg.policy).eval()
    save_checkpoint(tmp_path / "c.pt", policy, cfg)
    rgb, depth, _ = _scene()
    pred, depth_range = viz.depth_net_prediction(str(tmp_path / "c.pt"), rgb)
    assert pred.shape == depth.shape and depth_range == (0.5, 1.0)
    x = (torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255 - policy.img_mean) / policy.img_std
    with torch.no_grad():
        np.testing.assert_allclose(pred, policy.depth_net(x)[0, 0].numpy(), rtol=1e-5, atol=1e-6)
    args = _scene_files(tmp_path, rgb, depth)
    assert viz.main([*args, "--depth-net", str(tmp_path / "c.pt")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert {"gt", "noreal3d_paper", "noreal3d_default"} <= set(printed["files"])
    assert np.isfinite(printed["metrics"]["noreal3d_default"]["chamfer_m"])
    assert viz.main([*args, "--depth-net", str(tmp_path / "missing.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_cloud_omitted_this_run_leaves_no_older_file_behind(tmp_path, capsys) -> None:
    """A depth net that predicts d_pred <= 0 everywhere has no naive 1/d_pred cloud: the naive.ply of an earlier
    run into the same --out must not stay there to pass for this run's."""
    from nr3d_export import build_policy, get_config, save_checkpoint

    cfg = get_config("tiny")
    policy = build_policy(cfg.policy).eval()
    with torch.no_grad():  # d_pred = -1 on every pixel
        policy.depth_net.out.weight.zero_()
        policy.depth_net.out.bias.fill_(-1.0)
    save_checkpoint(tmp_path / "neg.pt", policy, cfg)
    rgb, depth, _ = _scene()
    args = _scene_files(tmp_path, rgb, depth)
    assert viz.main(args) == 0  # the affine prediction: every cloud, naive.ply among them
    first = json.loads(capsys.readouterr().out)
    assert (tmp_path / "o" / "naive.ply").exists() and "naive" in first["files"]
    assert viz.main([*args, "--depth-net", str(tmp_path / "neg.pt")]) == 0
    second = json.loads(capsys.readouterr().out)
    assert "omitted" in second["metrics"]["naive"] and "naive" not in second["files"]
    assert not (tmp_path / "o" / "naive.ply").exists()
    assert (tmp_path / "o" / "gt.ply").exists() and (tmp_path / "o" / "metrics.json").exists()
    assert not [p.name for p in (tmp_path / "o").iterdir() if p.name.startswith(".")]  # no temporaries


def test_unusable_out_is_a_clear_error_and_a_failed_write_leaves_no_half_result(tmp_path, capsys) -> None:
    rgb, depth, _ = _scene()
    cv2.imwrite(str(tmp_path / "im.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.save(tmp_path / "d.npy", depth)
    args = ["--image", str(tmp_path / "im.png"), "--depth", str(tmp_path / "d.npy")]
    (tmp_path / "afile").write_text("x")
    for out, needle in (("afile", "is not a directory"), ("afile/o", "cannot be made")):
        assert viz.main([*args, "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err
        assert "ConfigError" in err and needle in err and "Traceback" not in err
    # a directory where metrics.json goes: the write fails after the clouds are ready; none of them may be left
    out = tmp_path / "o"
    (out / "metrics.json").mkdir(parents=True)
    assert viz.main([*args, "--out", str(out)]) == 2
    assert "cannot write the results" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]
