"""experiments/depth_probe.py: how far a policy's pseudo point cloud is from the true geometry, frame by frame."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import experiment_scripts
import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def dp():
    return experiment_scripts.load("depth_probe")


@pytest.fixture(scope="module")
def scene(dp):
    return dp.frames("touch_cube", "front", (96, 128), 2, 0)


def tiny_checkpoint(path: Path, **policy: object) -> Path:
    from nr3d_export import build_policy, get_config, save_checkpoint

    cfg = get_config("tiny")
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, **policy))
    torch.manual_seed(0)
    save_checkpoint(path, build_policy(cfg.policy).eval(), cfg)
    return path


def test_scores_tell_true_reversed_and_scrambled_disparity_apart(dp, scene) -> None:
    rng = np.random.default_rng(0)
    true = [1.0 / depth for _, depth, _ in scene]  # the exact disparity: near and far in their order
    reversed_ = [depth.copy() for _, depth, _ in scene]  # larger where farther: the order upside down
    scrambled = [rng.permutation(d.ravel()).reshape(d.shape) for d in true]
    a, b, c = (dp.cloud_scores(p, scene, (0.25, 1.0)) for p in (true, reversed_, scrambled))
    assert a["spearman"]["min"] > 0.999
    assert b["spearman"]["max"] < -0.999
    assert abs(c["spearman"]["median"]) < 0.1
    for key in ("similarity_rms_m", "chamfer_m"):
        assert a[key]["median"] < c[key]["median"] and a[key]["median"] < b[key]["median"]
    for s in (a, b, c):
        for v in s.values():
            assert v["min"] <= v["median"] <= v["max"]
    # two distinct layouts: the figures are per frame, so min and max differ
    assert c["similarity_rms_m"]["min"] < c["similarity_rms_m"]["max"]
    with pytest.raises(ValueError, match="one per frame"):
        dp.cloud_scores(true[:1], scene, (0.25, 1.0))


def test_a_checkpoint_is_scored_with_its_own_depth_net_and_range(dp, scene, tmp_path) -> None:
    from nr3d_export.checkpoint import load_checkpoint
    from nr3d_export.viz import policy_disparity

    path = tiny_checkpoint(tmp_path / "c.pt", depth_range=(0.5, 1.0), branch_dropout=0.5)
    row = dp.probe_checkpoint(path, scene, "front")
    policy = load_checkpoint(path).policy
    preds = [policy_disparity(policy, rgb) for rgb, _, _ in scene]
    assert row["depth_range"] == [0.5, 1.0] and row["branch_dropout"] == 0.5 and row["fusion"] == "add"
    want = dp.cloud_scores(preds, scene, (0.5, 1.0))
    assert {k: row[k] for k in want} == want
    # the floor beside it: the exact disparity through the same range, far closer than an untrained net
    assert row["true_disparity"]["spearman"] > 0.999
    assert row["true_disparity"]["similarity_rms_m"] < want["similarity_rms_m"]["median"]
    # the range changes the cloud, so the project's default range would have given other figures
    assert dp.cloud_scores(preds, scene, (0.25, 1.0))["similarity_rms_m"] != want["similarity_rms_m"]


def test_cli_scores_every_checkpoint_on_the_same_frames_and_refuses_bad_ones(tmp_path) -> None:
    run = functools.partial(experiment_scripts.run, "depth_probe")

    a = str(tiny_checkpoint(tmp_path / "a.pt"))
    b = str(tiny_checkpoint(tmp_path / "b.pt", depth_range=(0.5, 1.0)))
    r = run(a, b, a, "--task", "touch_cube", "--frames", "2")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)  # one JSON object, nothing else on stdout
    assert out["frames"] == 2 and out["camera"] == "front"
    assert [x["checkpoint"] for x in out["checkpoints"]] == [a, b, a]
    first, second, again = out["checkpoints"]
    assert first == again  # the same checkpoint on the same frames: the same figures
    assert first["spearman"] != second["spearman"] or first["chamfer_m"] != second["chamfer_m"]
    r = run(
        a, str(tiny_checkpoint(tmp_path / "2d.pt", fusion="none")), "--task", "touch_cube", "--frames", "1"
    )
    assert r.returncode == 2 and "has no depth net" in r.stderr and r.stdout == ""
    front = str(tiny_checkpoint(tmp_path / "front.pt", cameras=("front",)))
    r = run(front, "--task", "touch_cube", "--camera", "side", "--frames", "1")
    assert r.returncode == 2 and "not on 'side'" in r.stderr
    r = run(str(tmp_path / "missing.pt"), "--task", "touch_cube")
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = run(a, "--task", "touch_cube", "--frames", "0")
    assert r.returncode == 2 and "--frames must be at least 1" in r.stderr
