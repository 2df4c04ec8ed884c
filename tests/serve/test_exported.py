"""The service on real policies exported by nr3d-export (tiny ACT and tiny diffusion with its ONNX DDIM loop)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import zenoh
from serve_helpers import Server, running_server

from nr3d_serve.errors import TransportError
from nr3d_serve.remote import HttpPolicy, ZenohPolicy
from nr3d_serve.runtime import OnnxPolicy
from nr3d_serve.spec import Observation, intrinsics_from_fov, scale_intrinsics
from nr3d_serve.zenoh_config import build_zenoh_config, open_session


def observation(spec, seed: int, h: int = 120, w: int = 160) -> Observation:
    rng = np.random.default_rng(seed)
    ims = {c.name: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in spec.cameras}
    k = {c.name: intrinsics_from_fov(h, w, 55.0) for c in spec.cameras}
    return Observation(ims, rng.uniform(-0.5, 0.5, spec.state_dim), k, seq=seed)


def test_exported_act_policy_matches_onnxruntime_on_prepared_inputs(tiny_onnx: Path) -> None:
    pol = OnnxPolicy(tiny_onnx, threads=1)
    try:
        spec = pol.spec
        cam = spec.cameras[0]
        o = observation(spec, 1)
        got = pol.infer(o)
        assert got.actions.shape == (spec.chunk_size, spec.action_dim) and got.names == spec.action_names
        # what the service must have fed: images resized to the input size, K scaled with them
        ims = np.stack(
            [
                cv2.resize(o.images[c.name], (cam.width, cam.height), interpolation=cv2.INTER_AREA)
                for c in spec.cameras
            ]
        )
        ks = np.stack(
            [scale_intrinsics(o.intrinsics[c.name], cam.width / 160, cam.height / 120) for c in spec.cameras]
        )
        sess = ort.InferenceSession(str(tiny_onnx), providers=["CPUExecutionProvider"])
        want = sess.run(
            ["actions"],
            {"images": ims[None], "intrinsics": ks[None], "state": o.state[None].astype(np.float32)},
        )[0][0]
        np.testing.assert_allclose(got.actions, want, rtol=1e-4, atol=1e-4)
    finally:
        pol.close()


def test_exported_diffusion_policy_gets_seeded_noise(tiny_onnx_diffusion: Path) -> None:
    pol = OnnxPolicy(tiny_onnx_diffusion, threads=1, seed=3)
    try:
        assert pol.has_noise and pol.spec.head == "diffusion"
        o = observation(pol.spec, 2)
        a, b = pol.infer(o).actions, pol.infer(o).actions
        assert np.all(np.isfinite(a)) and not np.allclose(a, b)
        pol.reset()
        np.testing.assert_array_equal(pol.infer(o).actions, a)
    finally:
        pol.close()


@pytest.fixture(scope="module")
def server(tiny_onnx: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    env = {"NR3D_MODEL": str(tiny_onnx), "NR3D_ROBOTS": "koch1,koch2"}
    with running_server(env, tmp_path_factory.mktemp("exported") / "s.log") as srv:
        yield srv


def test_exported_policy_served_over_http_and_zenoh_agree(server: Server, tiny_onnx: Path) -> None:
    session: zenoh.Session = open_session(build_zenoh_config("peer", connect=server.zenoh))
    try:
        hp = HttpPolicy(server.url, image_encoding="png")
        zp = ZenohPolicy(session, "koch1", timeout=20.0, image_encoding="png")
        spec = hp.spec
        assert spec.camera_names == zp.spec.camera_names and spec.chunk_size == 20
        o = observation(spec, 4)
        a, b = hp.infer(o), zp.infer(o)
        assert a.seq == b.seq == 4
        np.testing.assert_allclose(a.actions, b.actions, rtol=1e-5, atol=1e-5)
        hp.close()
        # NR3D_ROBOTS lists the robots served: another robot id finds no queryable
        with pytest.raises(TransportError, match="no answer on nr3d/intruder/act"):
            ZenohPolicy(session, "intruder", timeout=1.0).infer(o)
    finally:
        session.close()
