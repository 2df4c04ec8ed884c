"""The HTTP API against a real uvicorn subprocess: every endpoint, auth, batching, bad input, schemathesis."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from contract_model import reference_actions
from serve_helpers import REPO, Server, load_json, metric_value, png_claiming, running_server

from nr3d_serve.errors import ConfigError, InputError, Nr3dError, TransportError
from nr3d_serve.protocol import EncodedImage, FrameMessage, decode_actions, encode_frame, now_ns
from nr3d_serve.remote import HttpPolicy, observation_to_frame
from nr3d_serve.runtime import encode_image
from nr3d_serve.spec import Observation, intrinsics_from_fov, scale_intrinsics

CAMS = ("front", "wrist")
BODY_LIMIT = 200_000
PIXEL_LIMIT = 100 * 100  # the module server's NR3D_MAX_IMAGE_PIXELS


@pytest.fixture(scope="module")
def server(models: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    env = {
        "NR3D_MODEL": str(models["trunk"]),
        "NR3D_ZENOH_ENABLED": "false",
        "NR3D_MAX_BODY_BYTES": str(BODY_LIMIT),
        "NR3D_MAX_BATCH": "8",
        "NR3D_BATCH_WINDOW_MS": "2",
        "NR3D_MAX_IMAGE_PIXELS": str(PIXEL_LIMIT),
    }
    with running_server(env, tmp_path_factory.mktemp("http") / "server.log") as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=10) as c:
        yield c


def rgb(seed: int, h: int = 48, w: int = 80) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def K(h: int = 48, w: int = 80) -> list[list[float]]:
    return intrinsics_from_fov(h, w, 60.0).tolist()


def form(seed: int = 0, state: object = None, intr: object = "default", cams=CAMS, enc: str = "png") -> dict:
    files = {
        c: (f"{c}.{enc}", encode_image(rgb(seed + i), c, enc).data, f"image/{enc}")
        for i, c in enumerate(cams)
    }
    data = {"state": json.dumps(list(np.linspace(-1, 1, 6) + seed) if state is None else state)}
    if intr == "default":
        intr = {c: K() for c in cams}
    if intr is not None:
        data["intrinsics"] = json.dumps(intr)
    return {"files": files, "data": data}


def expected(seed: int, model: Path) -> np.ndarray:
    # resized as nr3d-train resizes frames (INTER_AREA both ways), so the service feeds what the policy learnt from
    ims = np.stack([cv2.resize(rgb(seed + i), (64, 64), interpolation=cv2.INTER_AREA) for i in range(2)])
    k = scale_intrinsics(np.array([K(), K()], np.float32), 64 / 80, 64 / 48)
    return reference_actions(ims, k, (np.linspace(-1, 1, 6) + seed).astype(np.float32), model)


def test_health_ready_policy_docs(client: httpx.Client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"ready": True, "model_loaded": True, "zenoh": None}
    p = client.get("/v1/policy").json()
    assert p["model_id"] == "trunk" and p["head"] == "act" and p["chunk_size"] == 4 and p["warnings"] == []
    assert [c["name"] for c in p["cameras"]] == list(CAMS) and p["cameras"][0]["height"] == 64
    assert len(p["state_names"]) == 6 and p["action_names"][-1] == "gripper.pos"
    assert client.get("/docs").status_code == 200
    doc = client.get("/openapi.json").json()
    body = doc["paths"]["/v1/act"]["post"]["requestBody"]["content"]
    assert {"front", "wrist", "state"} <= set(body["multipart/form-data"]["schema"]["properties"])
    assert body["multipart/form-data"]["schema"]["required"] == ["front", "wrist", "state"]
    assert metric_value(client.get("/metrics").text, "nr3d_model_loaded") == 1


def test_act_multipart_answers_the_models_actions(client: httpx.Client, models: dict[str, Path]) -> None:
    r = client.post("/v1/act", **_with_seq(form(3), 17))
    assert r.status_code == 200, r.text
    j = r.json()
    assert j["seq"] == 17 and j["model_id"] == "trunk" and len(j["names"]) == 6
    assert set(j["timing_ms"]) == {"decode", "queue", "inference", "total"}
    np.testing.assert_allclose(np.array(j["actions"]), expected(3, models["trunk"]), rtol=1e-4, atol=1e-4)


def _with_seq(f: dict, seq: int) -> dict:
    f["data"]["seq"] = str(seq)
    return f


def test_act_octet_stream_frame_json_and_binary_replies(
    client: httpx.Client, models: dict[str, Path]
) -> None:
    ims = [encode_image(rgb(5 + i), c, "png") for i, c in enumerate(CAMS)]
    k = {c: np.array(K(), np.float32) for c in CAMS}
    want = expected(5, models["trunk"])

    def body() -> bytes:  # stamped now: frames older than NR3D_MAX_FRAME_AGE_MS are refused as stale
        return encode_frame(
            FrameMessage("r", 9, now_ns(), ims, (np.linspace(-1, 1, 6) + 5).astype(np.float32), k)
        )

    h = {"Content-Type": "application/octet-stream"}
    j = client.post("/v1/act", content=body(), headers=h).json()
    np.testing.assert_allclose(np.array(j["actions"]), want, rtol=1e-4, atol=1e-4)
    r = client.post("/v1/act", content=body(), headers=dict(h, Accept="application/octet-stream"))
    assert r.status_code == 200, r.text
    chunk, header = decode_actions(r.content)
    assert chunk.seq == 9 and header["robot_id"] == "r"  # copied from the frame, as on Zenoh
    np.testing.assert_allclose(chunk.actions, want, rtol=1e-4, atol=1e-4)
    # the remote client speaks exactly this
    pol = HttpPolicy(server_url(client))
    assert pol.spec.camera_names == CAMS
    obs = Observation({c: rgb(5 + i) for i, c in enumerate(CAMS)}, np.linspace(-1, 1, 6) + 5, k, seq=4)
    pol.image_encoding = "png"
    out = pol.infer(obs)
    assert out.seq == 4
    np.testing.assert_allclose(out.actions, want, rtol=1e-4, atol=1e-4)
    with pytest.raises(InputError, match="state has 2 values"):
        pol.infer(Observation(obs.images, np.zeros(2), k))
    # a stale frame is the transport's problem (send a fresh one), not the caller's input: TransportError
    old = dataclasses.replace(obs, stamp_ns=time.time_ns() - 60 * 10**9)
    with pytest.raises(TransportError, match="ms old") as stale:
        pol.infer(old)
    assert not isinstance(stale.value, InputError)
    # each thread keeps its own connection; close() closes every one of them
    with ThreadPoolExecutor(3) as ex:
        conns = list(ex.map(lambda _: (pol.infer(obs), pol._conn())[1], range(3)))
    assert all(c.sock is not None for c in conns)
    pol.close()
    assert all(c.sock is None for c in conns)
    assert pol.infer(obs).seq == 4  # and the client still works afterwards, on fresh connections
    # a kept-alive connection dropped while idle (the server's keep-alive timeout): retried on a fresh one
    pol._conn().sock.shutdown(socket.SHUT_RDWR)
    assert pol.infer(obs).seq == 4
    # a body over NR3D_MAX_BODY_BYTES is the caller's input (413), like 400/415/422
    big = Observation({c: rgb(i, 300, 300) for i, c in enumerate(CAMS)}, obs.state, k)
    with pytest.raises(InputError, match=r"\(413\)"):
        pol.infer(big)
    pol.close()
    stamp = observation_to_frame(obs, "r").stamp_ns  # an observation without a stamp is sent stamped now
    assert abs(stamp - now_ns()) < 5 * 10**9
    # the url's path prefixes every route (a service behind a reverse proxy): here it leads nowhere
    with pytest.raises(TransportError, match="answered 404"):
        _ = HttpPolicy(server_url(client) + "/behind/a/proxy").spec
    assert HttpPolicy(server_url(client) + "/").spec.camera_names == CAMS
    with pytest.raises(InputError, match="must look like"):
        HttpPolicy("http://:8000")


def server_url(client: httpx.Client) -> str:
    return str(client.base_url).rstrip("/")


def _bad_requests() -> list[tuple[str, dict, int, str]]:
    good = form(1)
    trunc = encode_image(rgb(1), "front", "jpeg").data
    cases = [
        (
            "not an image",
            _replace_file(good, "front", b"hello there, not an image"),
            422,
            "not a JPEG or PNG",
        ),
        ("truncated jpeg", _replace_file(good, "front", trunc[: len(trunc) // 2]), 422, "truncated"),
        ("bomb png", _replace_file(good, "front", png_claiming(50000, 50000)), 422, "over the limit"),
        (  # a real image, just over this service's NR3D_MAX_IMAGE_PIXELS (the test images are 48x80)
            "over NR3D_MAX_IMAGE_PIXELS",
            _replace_file(good, "front", encode_image(rgb(1, 100, 101), "front", "png").data),
            422,
            f"over the limit of {PIXEL_LIMIT}",
        ),
        ("unknown camera", form(1, cams=("front", "wrist", "top")), 422, "unknown ['top']"),
        ("missing camera", form(1, cams=("front",), intr={"front": K()}), 422, "missing ['wrist']"),
        ("state length", form(1, state=[1, 2, 3]), 422, "state has 3 values, the policy expects 6"),
        ("nan state", _raw_state(good, "[NaN, 0, 0, 0, 0, 0]"), 422, "NaN or infinite"),
        ("inf state", _raw_state(good, "[Infinity, 0, 0, 0, 0, 0]"), 422, "NaN or infinite"),
        ("state not json", _raw_state(good, "[1, 2,"), 400, "not valid JSON"),
        ("state of strings", form(1, state=["a"] * 6), 422, "array of numbers"),
        ("state nested", form(1, state=[[0, 0, 0], [0, 0, 0]]), 422, "flat JSON array of 6 numbers"),
        (
            "no state",
            {"files": good["files"], "data": {"intrinsics": good["data"]["intrinsics"]}},
            422,
            "missing 'state'",
        ),
        ("zero focal", form(1, intr={c: [[0, 0, 40], [0, 50, 24], [0, 0, 1]] for c in CAMS}), 422, "fx=0.0"),
        (
            "negative focal",
            form(1, intr={c: [[50, 0, 40], [0, -5, 24], [0, 0, 1]] for c in CAMS}),
            422,
            "fy=-5.0",
        ),
        ("K wrong size", form(1, intr={c: [1, 2, 3] for c in CAMS}), 422, "3x3"),
        ("K unknown camera", form(1, intr={"front": K(), "wrist": K(), "top": K()}), 422, "unknown camera"),
        ("no intrinsics", form(1, intr=None), 422, "intrinsics for camera 'front' are required"),
        ("seq not int", _with_seq(form(1), "x"), 422, "'seq' must be an integer"),
        ("seq beyond int64", _with_seq(form(1), 2**63), 422, "'seq' must fit a signed 64-bit integer"),
        # what json and numpy refuse with errors of their own: never a 500
        (
            "state over the digit limit",
            _raw_state(good, "[" + "1" * 5000 + ",0,0,0,0,0]"),
            400,
            "not valid JSON",
        ),
        ("state nested deeply", _raw_state(good, "[" * 20_000 + "]" * 20_000), 400, "nested too deeply"),
        ("state 400-digit int", _raw_state(good, "[1" + "0" * 400 + ",0,0,0,0,0]"), 422, "beyond float32"),
        ("state beyond float32", _raw_state(good, "[1e300,0,0,0,0,0]"), 422, "beyond float32"),
        # finite inputs the graph overflows on: refused like bad input, nothing answered (docs/serving.md)
        ("actions not finite", form(1, state=[3e38] * 6), 422, "the policy produced NaN or infinite actions"),
        (  # within float32 as sent, beyond it once the 48-row image is scaled to the model's 64 rows
            "K overflows when scaled",
            form(1, intr={c: [[50, 0, 40], [0, 3e38, 24], [0, 0, 1]] for c in CAMS}),
            422,
            "scaled to the model's 64x64 input",
        ),
        (
            "K beyond float32",
            form(1, intr={c: [[1e300, 0, 40], [0, 50, 24], [0, 0, 1]] for c in CAMS}),
            422,
            "beyond float32",
        ),
    ]
    return cases


def _frame_bytes(height: object = None, extra: bytes | None = None) -> bytes:
    """A protocol frame for the test policy, with a mistyped image height or an extra camera's bytes."""
    msg = FrameMessage(
        "r", 3, 0, [encode_image(rgb(i), c, "png") for i, c in enumerate(CAMS)], np.zeros(6), None
    )
    if extra is not None:
        msg.images.append(EncodedImage("extra", "png", extra, 0, 0))
    buf = encode_frame(msg)
    if height is None:
        return buf
    hlen = int.from_bytes(buf[8:12], "little")
    header = json.loads(buf[12 : 12 + hlen])
    header["images"][0]["height"] = height
    h = json.dumps(header).encode()
    return buf[:8] + len(h).to_bytes(4, "little") + h + buf[12 + hlen :]


def _replace_file(f: dict, cam: str, data: bytes) -> dict:
    files = dict(f["files"])
    files[cam] = (f"{cam}.bin", data, "application/octet-stream")
    return {"files": files, "data": dict(f["data"])}


def _raw_state(f: dict, text: str) -> dict:
    return {"files": f["files"], "data": dict(f["data"], state=text)}


def test_bad_input_corpus_is_refused_clearly_and_the_service_keeps_serving(
    client: httpx.Client, server: Server, models: dict[str, Path]
) -> None:
    for name, kwargs, status, msg in _bad_requests():
        r = client.post("/v1/act", **kwargs)
        assert r.status_code == status, (name, r.status_code, r.text)
        assert msg in r.json()["detail"], (name, r.json())
    raw = [
        ("text/plain", b"hello", 415, "not supported"),
        ("multipart/form-data", b"--x\r\n", 400, "boundary"),
        (
            "multipart/form-data; boundary=abc",
            b'--abc\r\nContent-Disposition: form-data; name="s"\r\n\r\nxx',
            400,
            "truncated",
        ),
        ("application/octet-stream", b"\x00" * 40, 400, "bad magic"),
        ("application/octet-stream", b"NR3D\x01\x01\x00\x00\xff\xff\x00\x00{}", 400, "header length"),
        ("application/octet-stream", b"x" * (BODY_LIMIT + 1), 413, "exceeds the limit"),
        ("application/octet-stream", b"x" * BODY_LIMIT, 400, "bad magic"),  # at the limit: read, then parsed
        (  # one camera's image twice: refused, not one of them taken for that camera
            "multipart/form-data; boundary=abc",
            b'--abc\r\nContent-Disposition: form-data; name="front"\r\n\r\nx\r\n'
            b'--abc\r\nContent-Disposition: form-data; name="front"\r\n\r\ny\r\n--abc--\r\n',
            400,
            "multipart part 'front' appears twice",
        ),
        (
            "application/octet-stream",
            _frame_bytes(height="48px"),
            400,
            "height must be a non-negative integer",
        ),
        # an image under a name the policy lacks is refused before any image is decoded
        ("application/octet-stream", _frame_bytes(extra=b"not an image"), 422, "unknown ['extra']"),
    ]
    for ctype, body, status, msg in raw:
        r = client.post("/v1/act", content=body, headers={"Content-Type": ctype})
        assert r.status_code == status, (ctype, r.text)
        assert msg in r.json()["detail"], (ctype, r.json())
    # a body over the limit sent without Content-Length (chunked) is cut off while reading
    r = client.post(
        "/v1/act", content=iter([b"y" * 50_000] * 5), headers={"Content-Type": "application/octet-stream"}
    )
    assert r.status_code == 413
    r = client.post(  # exactly the limit, chunked: read whole (then refused as no frame)
        "/v1/act", content=iter([b"y" * 50_000] * 4), headers={"Content-Type": "application/octet-stream"}
    )
    assert r.status_code == 400 and "bad magic" in r.json()["detail"], r.text
    stale = encode_frame(
        FrameMessage("r", 1, now_ns() - 10**10, [encode_image(rgb(0), c) for c in CAMS], np.zeros(6), None)
    )
    r = client.post("/v1/act", content=stale, headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 422 and r.json()["code"] == "stale"
    ok_before = metric_value(server.metrics(), "nr3d_requests_total", transport="http", outcome="ok")
    r = client.post("/v1/act", **form(2))
    assert r.status_code == 200
    ok_after = metric_value(server.metrics(), "nr3d_requests_total", transport="http", outcome="ok")
    assert ok_after == ok_before + 1  # an answered request is counted as answered
    np.testing.assert_allclose(
        np.array(r.json()["actions"]), expected(2, models["trunk"]), rtol=1e-4, atol=1e-4
    )
    assert server.proc.poll() is None
    text = server.metrics()
    assert metric_value(text, "nr3d_requests_total", transport="http", outcome="bad_request") >= 20
    # refusals raised before the handler's own checks are counted too, by outcome
    assert metric_value(text, "nr3d_requests_total", transport="http", outcome="unsupported_media_type") >= 1
    assert metric_value(text, "nr3d_requests_total", transport="http", outcome="too_large") >= 2
    assert metric_value(text, "nr3d_requests_total", transport="http", outcome="stale") >= 1
    assert metric_value(text, "nr3d_stale_frames_dropped_total") >= 1


def test_a_client_that_disconnects_mid_body_is_not_an_internal_error(
    client: httpx.Client, server: Server
) -> None:
    """A robot whose link drops while it uploads a frame is not a service bug: no 500-path, no traceback."""
    import socket

    before = metric_value(server.metrics(), "nr3d_requests_total", transport="http", outcome="internal")
    with socket.create_connection(("127.0.0.1", server.port)) as s:
        s.sendall(
            b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
            b"Content-Length: 100000\r\n\r\n" + b"NR3D" * 10
        )
        time.sleep(0.3)
    time.sleep(0.5)
    after = metric_value(server.metrics(), "nr3d_requests_total", transport="http", outcome="internal")
    assert after == before
    assert "ClientDisconnect" not in server.log()
    assert client.post("/v1/act", **form(3)).status_code == 200


def test_a_multipart_body_of_many_parts_is_refused_before_it_is_all_parsed(client: httpx.Client) -> None:
    """A body within the size limit made of thousands of tiny parts: parsing it in Python takes seconds (on the
    event loop, every other request waits), so it is refused at the first part past what the policy reads."""
    body = b"".join(
        b'--b\r\nContent-Disposition: form-data; name="x%d"\r\n\r\nv\r\n' % i for i in range(3000)
    )
    r = client.post(
        "/v1/act", content=body + b"--b--\r\n", headers={"Content-Type": "multipart/form-data; boundary=b"}
    )
    assert r.status_code == 400 and "parts" in r.json()["detail"], r.text


def test_access_log_keeps_refusals_and_other_routes_but_not_answered_act_requests(
    client: httpx.Client, server: Server
) -> None:
    assert client.post("/v1/act?probe=answered", **form(3)).status_code == 200
    assert client.post("/v1/act?probe=refused", **form(3, state=[1.0])).status_code == 422
    malformed = {"content": b"\x00" * 40, "headers": {"Content-Type": "application/octet-stream"}}
    assert client.post("/v1/act?probe=malformed", **malformed).status_code == 400
    assert client.get("/healthz?probe=health").status_code == 200
    deadline = time.monotonic() + 10
    while "/healthz?probe=health" not in server.log() and time.monotonic() < deadline:
        time.sleep(0.05)
    log = server.log()
    assert '"GET /healthz?probe=health HTTP/1.1" 200' in log
    assert '"POST /v1/act?probe=refused HTTP/1.1" 422' in log
    assert '"POST /v1/act?probe=malformed HTTP/1.1" 400' in log
    assert "probe=answered" not in log


def test_concurrent_requests_are_batched_and_each_gets_its_own_answer(
    client: httpx.Client, server: Server, models: dict[str, Path]
) -> None:
    seeds = list(range(10, 26))
    single = {s: np.array(client.post("/v1/act", **_with_seq(form(s), s)).json()["actions"]) for s in seeds}

    def one(s: int) -> tuple[int, np.ndarray]:
        with httpx.Client(base_url=server.url, timeout=10) as c:
            j = c.post("/v1/act", **_with_seq(form(s), s)).json()
            return j["seq"], np.array(j["actions"])

    for _ in range(5):  # piling up behind a running batch is likely, not certain: a few rounds
        before = server.metrics()
        with ThreadPoolExecutor(len(seeds)) as ex:
            answers = list(ex.map(one, seeds))
        assert [a[0] for a in answers] == seeds
        for s, (_, act) in zip(seeds, answers, strict=True):
            np.testing.assert_allclose(act, single[s], rtol=1e-5, atol=1e-5)
        after = server.metrics()
        runs = metric_value(after, "nr3d_batch_size_count") - metric_value(before, "nr3d_batch_size_count")
        reqs = metric_value(after, "nr3d_batch_size_sum") - metric_value(before, "nr3d_batch_size_sum")
        assert reqs == len(seeds)
        if runs < reqs:
            break
    assert runs < reqs, "no batch of more than one request was seen in /metrics"
    for stage in ("decode", "queue", "inference", "total"):  # docs/serving.md's stages, each request once
        assert metric_value(after, "nr3d_stage_ms_count", stage=stage) == metric_value(
            after, "nr3d_requests_total", transport="http", outcome="ok"
        ), stage
    assert metric_value(after, "nr3d_batch_run_ms_count") == metric_value(after, "nr3d_batch_size_count")


def test_schemathesis_finds_no_server_errors(server: Server) -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "schemathesis.cli",
            "run",
            server.url + "/openapi.json",
            "--checks",
            "not_a_server_error",
            "--max-examples",
            "25",
            "--phases",
            "examples,coverage,fuzzing",
            "--seed",
            "1",
            "--no-shrink",
        ],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert server.proc.poll() is None


def test_auth_token_guards_v1_only(models: dict[str, Path], tmp_path: Path) -> None:
    env = {
        "NR3D_MODEL": str(models["act"]),
        "NR3D_ZENOH_ENABLED": "0",
        "NR3D_API_TOKEN": "s3cret-token",
        "NR3D_ACCESS_LOG_ACT": "true",  # and this server logs its answered /v1/act requests too
    }
    with running_server(env, tmp_path / "auth.log") as srv:

        def status(path: str, token: str | None) -> int:
            req = urllib.request.Request(srv.url + path)
            if token is not None:
                req.add_header("Authorization", f"Bearer {token}")
            try:
                with urllib.request.urlopen(req, timeout=5) as r:
                    return r.status
            except urllib.error.HTTPError as e:
                return e.code

        assert status("/v1/policy", None) == 401
        assert status("/v1/policy", "wrong") == 401
        assert status("/v1/policy", "s3cret-token") == 200
        assert (
            status("/healthz", None) == 200
            and status("/readyz", None) == 200
            and status("/metrics", None) == 200
        )
        f = form(0, intr={c: K() for c in CAMS})
        assert httpx.post(srv.url + "/v1/act", **f).status_code == 401
        assert (
            metric_value(srv.metrics(), "nr3d_requests_total", transport="http", outcome="unauthorized") == 1
        )
        pol = HttpPolicy(srv.url, token="s3cret-token")
        assert pol.spec.model_id == "contract-act"
        assert pol.infer(
            Observation(
                {c: rgb(i) for i, c in enumerate(CAMS)}, np.zeros(6), {c: np.array(K()) for c in CAMS}
            )
        ).actions.shape == (4, 6)
        assert load_json(srv.url + "/readyz")["ready"]
        assert '"POST /v1/act HTTP/1.1" 200' in srv.log()
        # /v1/act checks the header itself (not through FastAPI's dependency): the same rule as /v1/policy
        for header, ok in (
            ("Bearer s3cret-token", True),
            ("bearer s3cret-token", True),  # the scheme in any case
            ("Basic s3cret-token", False),
            ("Bearers3cret-token", False),
            ("Bearer s3cret-tokenX", False),
            ("Bearer", False),
            ("", False),
        ):
            codes = {
                httpx.get(srv.url + "/v1/policy", headers={"Authorization": header}).status_code,
                httpx.post(srv.url + "/v1/act", headers={"Authorization": header}, **f).status_code,
            }
            assert codes == ({200} if ok else {401}), (header, codes)
        # every /v1 route the OpenAPI document lists refuses a request without the token (/v1/act checks it
        # itself, outside the router's dependency: a route added beside it must too)
        paths = load_json(srv.url + "/openapi.json")["paths"]
        routes = [(m, p) for p, ops in paths.items() if p.startswith("/v1/") for m in ops]
        assert ("post", "/v1/act") in routes and ("get", "/v1/policy") in routes
        for method, path in routes:
            assert httpx.request(method.upper(), srv.url + path).status_code == 401, (method, path)


def test_startup_errors_name_the_setting(tmp_path: Path) -> None:
    env = {"NR3D_MODEL": str(tmp_path / "missing.onnx"), "NR3D_ZENOH_ENABLED": "0"}
    srv = Server(env, tmp_path / "bad.log")
    try:
        srv.proc.wait(60)
        assert srv.proc.returncode != 0
        assert "NR3D_MODEL" in srv.log() and "missing.onnx" in srv.log()
    finally:
        srv.stop()


def test_importing_and_starting_the_app_never_imports_torch(models: dict[str, Path]) -> None:
    code = (
        "import asyncio, sys\n"
        "import nr3d_serve.app as m\n"
        "async def main():\n"
        "    async with m.app.router.lifespan_context(m.app):\n"
        "        assert m.app.state.service.policy is not None\n"
        "asyncio.run(main())\n"
        "print('torch' in sys.modules)\n"
    )
    env = {"NR3D_MODEL": str(models["act"]), "NR3D_ZENOH_ENABLED": "false", "PATH": "/usr/bin:/bin"}
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_the_app_hands_its_settings_to_the_runtime_and_releases_everything_at_shutdown(
    models: dict[str, Path],
) -> None:
    """In-process, the app's lifespan: every runtime setting reaches the runtime (NR3D_SEED draws the noise
    this seed draws), the service is announced on Zenoh; on shutdown the announcement, the runtime, the
    gauge and the access-log filter all go."""
    from nr3d_serve.app import AnsweredActFilter, create_app
    from nr3d_serve.process import free_port
    from nr3d_serve.runtime import OnnxPolicy
    from nr3d_serve.settings import Settings
    from nr3d_serve.zenoh_config import build_zenoh_config, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(
        model=models["diffusion"],
        threads=1,
        seed=7,
        max_batch=3,
        batch_window_ms=4.0,
        concurrent_runs=2,
        max_image_pixels=5000,
        jpeg_reduced_decode=False,
        malloc_tuning=False,
        zenoh_listen=endpoint,
        instance="lifespan",
    )
    o = Observation(
        {c: rgb(i, 32, 32) for i, c in enumerate(CAMS)}, np.zeros(6), {c: K(32, 32) for c in CAMS}
    )
    p7, p0 = OnnxPolicy(models["diffusion"], threads=1, seed=7), OnnxPolicy(models["diffusion"], threads=1)
    try:
        seeded, unseeded = p7.infer(o).actions, p0.infer(o).actions
    finally:
        p7.close()
        p0.close()
    assert not np.allclose(seeded, unseeded)
    app = create_app(settings)
    access = logging.getLogger("uvicorn.access")
    robot = open_session(build_zenoh_config("peer", connect=endpoint))

    def announced() -> list[str]:
        return [str(r.ok.key_expr) for r in robot.liveliness().get("nr3d/service/*", timeout=1.0) if r.ok]

    async def run() -> tuple[OnnxPolicy, Any]:
        async with app.router.lifespan_context(app):
            service = app.state.service
            pol = service.policy
            np.testing.assert_array_equal(pol.infer(o).actions, seeded)
            b = pol._batcher
            assert (b._max_batch, b._window_s, b._slots) == (3, 0.004, 2)
            assert pol._sess.get_session_options().intra_op_num_threads == 1
            assert (pol.max_image_pixels, pol.jpeg_reduced_decode) == (5000, False)
            assert metric_value(service.metrics.render()[0].decode(), "nr3d_model_loaded") == 1
            assert any(isinstance(f, AnsweredActFilter) for f in access.filters)
            deadline = time.monotonic() + 10
            while announced() != ["nr3d/service/lifespan"] and time.monotonic() < deadline:
                time.sleep(0.1)
            assert announced() == ["nr3d/service/lifespan"]
            return pol, service
        raise AssertionError("unreachable")

    try:
        pol, service = asyncio.run(run())
        assert metric_value(service.metrics.render()[0].decode(), "nr3d_model_loaded") == 0
        assert not any(isinstance(f, AnsweredActFilter) for f in access.filters)
        assert service.zenoh is not None and not service.zenoh.up
        with pytest.raises(Nr3dError, match="closed"):
            pol.infer(o)
        deadline = time.monotonic() + 5
        while announced() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert announced() == []
    finally:
        robot.close()


def test_a_provider_this_install_lacks_stops_the_app_naming_it(models: dict[str, Path]) -> None:
    import onnxruntime as ort

    from nr3d_serve.app import create_app
    from nr3d_serve.settings import Settings

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    settings = Settings(model=models["act"], providers=["CUDAExecutionProvider"], zenoh_enabled=False)
    app = create_app(settings)

    async def run() -> None:
        async with app.router.lifespan_context(app):
            pass

    with pytest.raises(ConfigError, match="CUDAExecutionProvider"):
        asyncio.run(run())


def test_remote_clients_stay_light() -> None:
    # the robot side imports remote.py: no onnxruntime, no torch, and encoding a frame keeps it that way
    code = (
        "import sys, numpy as np\n"
        "from nr3d_serve.remote import HttpPolicy, ZenohPolicy, observation_to_frame\n"
        "from nr3d_serve.spec import Observation\n"
        "observation_to_frame(Observation({'front': np.zeros((8, 8, 3), np.uint8)}, np.zeros(6)), 'r')\n"
        "print(sorted(m for m in ('onnxruntime', 'torch', 'fastapi') if m in sys.modules))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_clean_env_keeps_the_callers_nr3d_settings_out(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from nr3d_serve.process import ServiceProcess

    monkeypatch.setenv("NR3D_API_TOKEN", "the-operators")
    monkeypatch.setenv("NR3D_MAX_BATCH", "2")
    kept = ServiceProcess(log_path=tmp_path / "a.log", env={"NR3D_SEED": "3"})
    clean = ServiceProcess(log_path=tmp_path / "b.log", env={"NR3D_SEED": "3"}, clean_env=True)
    assert kept.env["NR3D_API_TOKEN"] == "the-operators" and kept.env["NR3D_MAX_BATCH"] == "2"
    assert {k for k in clean.env if k.startswith("NR3D_")} == {
        "NR3D_ZENOH_MODE",
        "NR3D_ZENOH_LISTEN",
        "NR3D_THREADS",
        "NR3D_SEED",
    }
    assert clean.env["NR3D_ZENOH_LISTEN"] == clean.endpoint and clean.env["PATH"] == kept.env["PATH"]


@pytest.mark.parametrize("way", ["start", "launch_then_wait", "no_retries"])
def test_a_port_taken_before_the_first_start_is_replaced(
    models: dict[str, Path], tmp_path: Path, way: str
) -> None:
    """free_port() races with every other process on the host: a first start that finds its port taken picks
    new ports instead of failing; the port's holder keeps it. The tests' Server launches first and waits later
    (several services come up at once), so that way retries too."""
    import socket

    from nr3d_serve.process import ServiceProcess

    zenoh_on = way == "start"  # with Zenoh on, the retry's new endpoint is the one the service listens on
    env = {"NR3D_ZENOH_ENABLED": str(zenoh_on).lower(), "NR3D_INSTANCE": "retried"}
    svc = ServiceProcess(models["act"], log_path=tmp_path / "svc.log", env=env)
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        svc.http_port, svc.url = taken, f"http://127.0.0.1:{taken}"
        try:
            if way == "no_retries":  # port_tries <= 0 is one launch: it fails, and nothing is left running
                with pytest.raises(TransportError, match="address already in use"):
                    svc.start(port_tries=0)
                assert svc.proc is not None and svc.proc.poll() is not None and svc.http_port == taken
                return
            if way == "start":
                svc.start()
            else:
                svc.launch()
                svc.wait_ready()
            assert svc.http_port != taken and svc.get_json("/healthz")
            assert "address already in use" in svc.log_path.read_text().lower()  # the first try hit it
            if zenoh_on:
                from nr3d_serve.zenoh_config import build_zenoh_config, open_session

                robot = open_session(build_zenoh_config("peer", connect=svc.endpoint))
                try:
                    deadline, keys = time.monotonic() + 10, []
                    while not keys and time.monotonic() < deadline:
                        keys = [
                            str(r.ok.key_expr) for r in robot.liveliness().get("nr3d/service/*", timeout=1.0)
                        ]
                    assert keys == ["nr3d/service/retried"]
                finally:
                    robot.close()
            # SIGTERM, uvicorn's graceful shutdown (which re-raises the signal once done), never SIGKILL
            assert svc.stop() in (0, -signal.SIGTERM)
            if way == "start":  # once ready, a restart keeps its endpoints (robots reconnect to them)
                url = svc.url
                with socket.socket() as squatter:
                    squatter.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    squatter.bind(("127.0.0.1", svc.http_port))
                    squatter.listen()
                    with pytest.raises(TransportError, match="exited"):
                        svc.start()
                assert svc.url == url
        finally:
            svc.stop()


@pytest.mark.parametrize("reduced", [True, False])
def test_multipart_jpegs_take_the_frames_decode_path(
    models: dict[str, Path], tmp_path: Path, reduced
) -> None:
    """Large multipart JPEGs decode like a protocol frame's: at a reduced scale when the setting is on, with the
    intrinsics scaled along, so both answer what the runtime answers for the same bytes."""
    from nr3d_serve.runtime import OnnxPolicy

    yy, xx = np.mgrid[0:128, 0:160]
    jpegs = {
        c: encode_image(np.stack([yy + 40 * i, xx, yy // 2 + xx // 2], -1).astype(np.uint8), c, "jpeg").data
        for i, c in enumerate(CAMS)
    }
    k = {c: intrinsics_from_fov(128, 160, 50.0) for c in CAMS}
    state = np.linspace(-1, 1, 6).astype(np.float32)
    env = {"NR3D_MODEL": str(models["act"]), "NR3D_ZENOH_ENABLED": "false"}
    env["NR3D_JPEG_REDUCED_DECODE"] = "true" if reduced else "false"
    with running_server(env, tmp_path / "server.log") as srv:
        files = {c: (f"{c}.jpg", jpegs[c], "image/jpeg") for c in CAMS}
        data = {
            "state": json.dumps(state.tolist()),
            "intrinsics": json.dumps({c: k[c].tolist() for c in CAMS}),
        }
        r = httpx.post(srv.url + "/v1/act", files=files, data=data, timeout=10)
        assert r.status_code == 200, r.text
        assert r.json()["timing_ms"]["decode"] > 0  # the decode is inside the timed request now
    local = OnnxPolicy(models["act"], threads=1, jpeg_reduced_decode=reduced)
    try:
        frame = FrameMessage("", 0, 0, [EncodedImage(c, "jpeg", jpegs[c]) for c in CAMS], state, k)
        want = local.infer_frame(frame).actions
    finally:
        local.close()
    np.testing.assert_allclose(np.array(r.json()["actions"]), want, rtol=1e-5, atol=1e-6)


def test_a_client_pointed_at_another_server_says_so_and_bad_timeouts_are_refused() -> None:
    """HttpPolicy against a port where something else answers 200 (a web page, other JSON): a TransportError
    that says the url is not an nr3d service's, not a JSONDecodeError or KeyError; a timeout that could never
    wait (0, negative, NaN, inf) is refused at construction."""
    import http.server

    from nr3d_serve.errors import ConfigError, TransportError
    from nr3d_serve.remote import HttpPolicy

    bodies = iter([b"<html>hello</html>", b"{}", b"[1]"])

    class Other(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # the http.server API
            body = next(bodies)
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_: object) -> None:
            pass

    srv = http.server.HTTPServer(("127.0.0.1", 0), Other)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        for _ in range(3):
            pol = HttpPolicy(f"http://127.0.0.1:{srv.server_port}", timeout=2.0)
            with pytest.raises(TransportError, match="not an nr3d service's policy"):
                _ = pol.spec
            pol.close()
    finally:
        srv.shutdown()
    for bad in (0, -1, float("nan"), float("inf"), "5"):
        with pytest.raises(
            ConfigError, match=r"timeout=.* is invalid: expected a finite number of seconds > 0"
        ):
            HttpPolicy("http://127.0.0.1:1", timeout=bad)  # type: ignore[arg-type]


def test_the_client_timeout_bounds_the_whole_request_not_each_read() -> None:
    """A server that trickles its reply (one byte every 0.1 s) never lets a single read wait the timeout out:
    the call must still end at the timeout with a TransportError, so the executor holds and asks again."""
    import http.server

    from nr3d_serve.errors import TransportError
    from nr3d_serve.remote import HttpPolicy

    class Trickle(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # the http.server API
            self.send_response(200)
            self.send_header("Content-Length", "40")
            self.end_headers()
            for _ in range(40):  # 4 s in all
                self.wfile.write(b" ")
                self.wfile.flush()
                time.sleep(0.1)

        def log_message(self, *_: object) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Trickle)
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    pol = HttpPolicy(f"http://127.0.0.1:{srv.server_port}", timeout=0.5)
    try:
        with pytest.raises(TransportError, match=r"timed out|within the timeout"):
            _ = pol.spec
    finally:
        pol.close()
        srv.shutdown()
