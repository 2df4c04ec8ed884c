"""The bundled default policy (nr3d_serve/models/default.onnx): small, loads, answers, served with no settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from serve_helpers import load_json, running_server

from nr3d_serve.remote import HttpPolicy
from nr3d_serve.runtime import OnnxPolicy
from nr3d_serve.settings import DEFAULT_MODEL, Settings
from nr3d_serve.spec import Observation, intrinsics_from_fov

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def _observation(spec, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    cam = spec.cameras[0]
    ims = {c.name: rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8) for c in spec.cameras}
    k = {c.name: intrinsics_from_fov(cam.height, cam.width, 45.0) for c in spec.cameras}
    return Observation(ims, np.zeros(spec.state_dim, np.float32), k, seq=seed)


@pytest.fixture(scope="module")
def policy():
    pol = OnnxPolicy(DEFAULT_MODEL, threads=1)
    yield pol
    pol.close()


def test_default_model_is_bundled_small_and_says_how_it_was_trained() -> None:
    assert DEFAULT_MODEL.is_file(), f"{DEFAULT_MODEL} is missing from the package"
    assert DEFAULT_MODEL.stat().st_size < 10 * 2**20
    meta = ort.InferenceSession(str(DEFAULT_MODEL), providers=["CPUExecutionProvider"]).get_modelmeta()
    spec = json.loads(meta.custom_metadata_map["nr3d.spec"])
    training = spec["extra"]["training"]
    assert training["task"] == "touch_cube" and training["demonstrations"] > 0
    assert {"steps", "batch_size", "seed"} <= set(spec["extra"]["config"]["train"])
    assert 0.0 <= training["eval"]["success_rate"] <= 1.0 and training["eval"]["episodes"] > 0
    assert spec["extra"]["parity"], "the exporter's parity check figures are in the metadata"


def test_default_model_answers_with_the_spec_shapes(policy: OnnxPolicy) -> None:
    spec = policy.spec
    assert spec.action_names == JOINTS  # the sim dataset's joint names
    assert spec.state_names == spec.action_names and spec.head == "act"
    a = policy.infer(_observation(spec, 0))
    b = policy.infer(_observation(spec, 1))
    assert a.actions.shape == (spec.chunk_size, spec.action_dim) == (20, 6)
    assert a.actions.dtype == np.float32 and np.all(np.isfinite(a.actions))
    assert np.all(np.abs(a.actions) < 3.2), "joint targets in radians, inside the arm's ranges"
    assert a.model_id == spec.model_id
    # the policy reads its cameras: other images, other actions
    assert np.abs(a.actions - b.actions).max() > 1e-4


def test_settings_without_nr3d_model_resolve_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NR3D_MODEL", raising=False)
    assert Settings().model_path() == DEFAULT_MODEL


def test_the_app_with_no_configuration_serves_the_default(
    policy: OnnxPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("NR3D_MODEL", raising=False)
    with running_server({}, tmp_path / "service.log") as srv:
        info = load_json(srv.url + "/v1/policy")
        assert info["model_id"] == policy.spec.model_id
        assert [c["name"] for c in info["cameras"]] == list(policy.spec.camera_names)
        remote = HttpPolicy(srv.url, timeout=10.0)
        try:
            obs = _observation(policy.spec, 2)
            chunk = remote.infer(obs)
        finally:
            getattr(remote, "close", lambda: None)()
        assert chunk.model_id == policy.spec.model_id
        assert chunk.actions.shape == (policy.spec.chunk_size, policy.spec.action_dim)
        assert np.all(np.isfinite(chunk.actions))
