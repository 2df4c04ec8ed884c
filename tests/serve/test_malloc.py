"""The service's malloc thresholds (nr3d_serve/malloc.py): per-request buffers are reused, not faulted in anew."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from contract_model import build_contract_model
from serve_helpers import running_server

from nr3d_serve.malloc import _glibc, tune_malloc
from nr3d_serve.protocol import FrameMessage, now_ns
from nr3d_serve.remote import HttpPolicy, ZenohPolicy
from nr3d_serve.runtime import encode_image
from nr3d_serve.spec import intrinsics_from_fov
from nr3d_serve.zenoh_config import build_zenoh_config, open_session

glibc_only = pytest.mark.skipif(_glibc() is None, reason="the thresholds are glibc's")


def minor_faults(pid: int) -> int:
    """Minor page faults of the whole process so far (/proc/<pid>/stat, field 10)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[7])


def test_tune_malloc_refuses_thresholds_glibc_does_not_document() -> None:
    for kw, says in (
        ({"mmap_threshold": 0}, "mmap_threshold must be"),
        ({"mmap_threshold": 64 << 20}, "1..33554432"),
        ({"mmap_threshold": 1.5e6}, "got 1500000.0"),
        ({"trim_threshold": -1}, "trim_threshold must be"),
        ({"trim_threshold": True}, "trim_threshold must be"),
    ):
        with pytest.raises(ValueError, match=says):
            tune_malloc(**kw)
    assert tune_malloc() is (_glibc() is not None)


@glibc_only
def test_served_requests_reuse_their_buffers_on_both_transports(tmp_path: Path) -> None:
    # 224x224 two-camera frames: the decoded images and the stacked input are 150-300 KB each, sizes glibc
    # would otherwise serve by mmap or hand back to the kernel after each request
    model = build_contract_model(tmp_path / "m224.onnx", height=224, width=224)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:224, 0:224]
    base = np.stack([yy, xx, (yy + xx) // 2], axis=-1).astype(np.float32)
    images = [
        encode_image(np.clip(base + rng.normal(0, 8, base.shape), 0, 255).astype(np.uint8), cam)
        for cam in ("front", "wrist")
    ]
    k = {cam: intrinsics_from_fov(224, 224, 60.0) for cam in ("front", "wrist")}

    def frame(seq: int) -> FrameMessage:
        return FrameMessage("r0", seq, now_ns(), images, np.zeros(6, np.float32), k)

    env = {"NR3D_MODEL": str(model), "NR3D_THREADS": "1", "NR3D_MAX_FRAME_AGE_MS": "0"}
    env["NR3D_MALLOC_TUNING"] = "true"  # the default, whatever the caller's environment says
    with running_server(env, tmp_path / "server.log") as srv:
        session = open_session(build_zenoh_config("peer", connect=srv.zenoh))
        try:
            zp = ZenohPolicy(session, "r0", timeout=10.0)
            hp = HttpPolicy(srv.url, timeout=30.0)
            per_request = {}
            # one transport after the other, as a service sees a Zenoh robot and then an HTTP one
            for name, pol in (("zenoh", zp), ("http", hp)):
                for i in range(40):
                    assert pol.infer_frame(frame(i)).seq == i
                before = minor_faults(srv.proc.pid)
                for i in range(100):
                    assert pol.infer_frame(frame(i)).seq == i
                per_request[name] = (minor_faults(srv.proc.pid) - before) / 100
            hp.close()
        finally:
            session.close()
    # about 200 a request (0.8 MB of fresh pages) on the second transport without the fixed thresholds
    assert per_request["zenoh"] < 20 and per_request["http"] < 20, per_request
