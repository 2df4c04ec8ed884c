"""The floor under the service's per-request overhead on this machine. Prints ONE JSON object.

    python bench/serve_floor.py                       # the 224x224 two-camera contract model, 6 blocks of 150
    python bench/serve_floor.py --model PATH.onnx --n 100 --blocks 4

The issue's overhead targets (Zenoh e2e - model <= 1.0 ms, HTTP <= 3 ms, two 224x224 JPEG frames) are a
property of the core as much as of the code. This bench answers "how much of the overhead is the service's
own?" by serving the same frames, in one run and in interleaved blocks, from:

- ``service``: the real service (``uvicorn nr3d_serve.app:app``, both transports), as bench/serve_latency.py
  starts it;
- ``minimal``: a bare server doing only what every request needs: the protocol decode, two ``cv2.imdecode``
  calls, one onnxruntime run, the protocol encode. Over Zenoh it answers inside the queryable's callback
  (no thread hand-off at all); over HTTP it is one FastAPI route on uvicorn, the run on the thread pool;
- ``minimal_no_jpeg`` (Zenoh only): the same without decoding the images (a preallocated array instead), which
  is what Zenoh, the protocol and the run cost alone.

Every variant is asked by the same client code (``ZenohPolicy`` / ``HttpPolicy``); a request's overhead is its
round trip minus the server's own inference time (``timing_ms.inference``). Also printed: the two JPEGs
decoded back to back in a tight loop in this process, which is what decoding costs when caches are warm and
the core never idles, and the service's minor page faults per request on each transport (nr3d_serve/malloc.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Request, Response
from starlette.concurrency import run_in_threadpool

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "serve"))
sys.path.insert(0, str(REPO / "bench"))


def _minimal_worker(model: str, decode_jpeg: bool) -> Any:
    """(payload bytes -> encoded actions bytes): the work every request needs, and nothing else."""
    import cv2
    import onnxruntime as ort

    from nr3d_serve.protocol import decode_frame, encode_actions
    from nr3d_serve.runtime import read_spec
    from nr3d_serve.spec import ActionChunk

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    spec = read_spec(dict(sess.get_modelmeta().custom_metadata_map), Path(model))
    names = {i.name for i in sess.get_inputs()}
    cam = spec.cameras[0]
    blank = np.zeros((len(spec.cameras), cam.height, cam.width, 3), np.uint8)
    flag = getattr(cv2, "IMREAD_COLOR_RGB", cv2.IMREAD_COLOR)
    rng = np.random.default_rng(0)

    def work(payload: bytes) -> bytes:
        t0 = time.perf_counter()
        f = decode_frame(payload)
        if decode_jpeg:
            ims = np.stack([cv2.imdecode(np.frombuffer(im.data, np.uint8), flag) for im in f.images])
        else:
            ims = blank
        feeds = {
            "images": ims[None],
            "intrinsics": np.stack([f.intrinsics[im.camera] for im in f.images]).astype(np.float32)[None],
        }
        if "state" in names:
            feeds["state"] = f.state[None]
        if "noise" in names:  # a diffusion head's x_T, drawn as the service draws it
            feeds["noise"] = rng.standard_normal((1, spec.chunk_size, spec.action_dim), dtype=np.float32)
        t1 = time.perf_counter()
        (out,) = sess.run(["actions"], feeds)
        t2 = time.perf_counter()
        timing = {
            "decode": (t1 - t0) * 1e3,
            "queue": 0.0,
            "inference": (t2 - t1) * 1e3,
            "total": (t2 - t0) * 1e3,
        }
        chunk = ActionChunk(out[0], spec.action_names, f.seq, f.stamp_ns, spec.model_id, timing)
        return encode_actions(chunk, robot_id=f.robot_id)

    return work


def serve_minimal(kind: str, model: str, port: int) -> None:
    """The minimal server (run as this file's child): ``zenoh``, ``zenoh_no_jpeg`` or ``http``."""
    work = _minimal_worker(model, decode_jpeg=kind != "zenoh_no_jpeg")
    if kind == "http":
        import uvicorn

        app = FastAPI()

        @app.post("/v1/act")
        async def act(request: Request) -> Response:
            out = await run_in_threadpool(work, await request.body())
            return Response(out, media_type="application/octet-stream")

        print("ready", flush=True)
        uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)
        return
    import zenoh

    from nr3d_serve.zenoh_config import build_zenoh_config, open_session

    def on_query(q: zenoh.Query) -> None:
        try:
            q.reply(str(q.key_expr), work(q.payload.to_bytes()), express=True)
        finally:
            q.drop()

    session = open_session(build_zenoh_config("peer", listen=f"tcp/127.0.0.1:{port}"))
    session.declare_queryable("nr3d/*/act", on_query)
    print("ready", flush=True)
    threading.Event().wait()


def _minor_faults(pid: int) -> int:
    """Minor page faults of a process so far (Linux /proc/<pid>/stat, field 10; 0 elsewhere)."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[7])
    except (OSError, IndexError, ValueError):
        return 0


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _wait_http(url: str, deadline: float) -> None:
    import urllib.error
    import urllib.request

    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url + "/docs", timeout=1.0).close()
            return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.1)
    raise RuntimeError(f"the minimal HTTP server at {url} did not come up")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--model", type=Path, help="an exported .onnx policy (default: the 224x224 contract model)"
    )
    ap.add_argument("--n", type=int, default=150, help="requests per variant in each block")
    ap.add_argument("--blocks", type=int, default=6, help="interleaved blocks (each variant once per block)")
    ap.add_argument(
        "--no-access-log", action="store_true", help="start the service with uvicorn's --no-access-log"
    )
    ap.add_argument("--serve", choices=("zenoh", "zenoh_no_jpeg", "http"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.n < 1 or args.blocks < 1:
        ap.error(f"--n and --blocks must be at least 1, got {args.n} and {args.blocks}")
    if args.serve is not None:
        serve_minimal(args.serve, str(args.model), args.port)
        return 0

    import cv2
    from contract_model import build_contract_model
    from serve_latency import frame_for

    from nr3d_serve.process import ServiceProcess, free_port
    from nr3d_serve.remote import HttpPolicy, ZenohPolicy
    from nr3d_serve.runtime import OnnxPolicy
    from nr3d_serve.zenoh_config import build_zenoh_config, open_session

    tmp = Path(tempfile.mkdtemp(prefix="nr3d-floor-"))
    model = args.model or build_contract_model(tmp / "contract224.onnx", height=224, width=224)
    probe = OnnxPolicy(model, threads=1)
    spec = probe.spec
    probe.close()
    make, jpeg_bytes = frame_for(spec)

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    children: list[subprocess.Popen[bytes]] = []
    srv = ServiceProcess(
        model,
        log_path=tmp / "service.log",
        env={"NR3D_MAX_FRAME_AGE_MS": "0"},
        threads=1,
        log_level="info",  # uvicorn's default: one access-log line per request
        uvicorn_args=["--no-access-log"] if args.no_access_log else [],
    )
    srv.launch()
    sessions: list[Any] = []
    clients: dict[str, Any] = {}
    try:
        ports = {}
        for kind in ("zenoh", "zenoh_no_jpeg", "http"):
            ports[kind] = free_port()
            cmd = [
                sys.executable,
                __file__,
                "--serve",
                kind,
                "--model",
                str(model),
                "--port",
                str(ports[kind]),
            ]
            p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE)
            children.append(p)
            assert p.stdout is not None
            # "ready" within 60 s, or the child is stuck or gone (its traceback is on this stderr)
            up, _, _ = select.select([p.stdout], [], [], 60.0)
            if not up or p.stdout.readline().strip() != b"ready":
                raise RuntimeError(f"the minimal {kind} server did not start within 60 s")
        srv.wait_ready()
        _wait_http(f"http://127.0.0.1:{ports['http']}", time.monotonic() + 30)

        def zenoh_client(endpoint: str) -> Any:
            s = open_session(build_zenoh_config("peer", connect=endpoint))
            sessions.append(s)
            return ZenohPolicy(s, "r0", timeout=10.0, spec=spec)

        clients = {
            "zenoh_service": zenoh_client(srv.endpoint),
            "zenoh_minimal": zenoh_client(f"tcp/127.0.0.1:{ports['zenoh']}"),
            "zenoh_minimal_no_jpeg": zenoh_client(f"tcp/127.0.0.1:{ports['zenoh_no_jpeg']}"),
            "http_service": HttpPolicy(srv.url, timeout=30.0, spec=spec),
            "http_minimal": HttpPolicy(f"http://127.0.0.1:{ports['http']}", timeout=30.0, spec=spec),
        }
        time.sleep(0.5)
        rows: dict[str, list[tuple[float, float, float]]] = {k: [] for k in clients}
        # the service process's minor page faults during each variant's blocks
        faults = dict.fromkeys(clients, 0)
        seq = 0
        for block in range(args.blocks + 1):  # block 0 warms every path up and is not counted
            for name, pol in clients.items():
                f0 = _minor_faults(srv.proc.pid) if srv.proc is not None else 0
                for _ in range(args.n if block else min(args.n, 30)):
                    seq += 1
                    t = time.perf_counter()
                    ch = pol.infer_frame(make("r0", seq))
                    e2e = (time.perf_counter() - t) * 1e3
                    if ch.seq != seq:
                        raise RuntimeError(f"{name} answered seq {ch.seq} to frame {seq}")
                    if block:
                        rows[name].append((e2e, ch.timing_ms["inference"], ch.timing_ms["decode"]))
                if block and srv.proc is not None:
                    faults[name] += _minor_faults(srv.proc.pid) - f0
    finally:  # the servers first, so nothing that fails below leaves a process behind
        for p in children:
            p.kill()
            p.wait(10)
        srv.stop()
        for pol in clients.values():
            with contextlib.suppress(Exception):
                pol.close()
        for s in sessions:
            with contextlib.suppress(Exception):
                s.close()
        shutil.rmtree(tmp, ignore_errors=True)

    def r3(x: float) -> float:
        return round(float(x), 3)

    variants = {}
    for name, r in rows.items():
        a = np.asarray(r)
        variants[name] = {
            "e2e_ms_p50": r3(np.median(a[:, 0])),
            "overhead_ms_p50": r3(np.median(a[:, 0] - a[:, 1])),
            "server_decode_ms_p50": r3(np.median(a[:, 2])),
            "inference_ms_p50": r3(np.median(a[:, 1])),
        }
        if name.endswith("_service"):
            variants[name]["service_minor_faults_per_request"] = round(faults[name] / len(r), 1)
    frame = make("r0", 0)
    flag = getattr(cv2, "IMREAD_COLOR_RGB", cv2.IMREAD_COLOR)
    tight = []
    for _ in range(300):
        t = time.perf_counter()
        for im in frame.images:
            cv2.imdecode(np.frombuffer(im.data, np.uint8), flag)
        tight.append((time.perf_counter() - t) * 1e3)
    out = {
        "model": str(args.model)
        if args.model
        else "the 224x224 two-camera contract model (built, then removed)",
        "cameras": [f"{c.name} {c.height}x{c.width}" for c in spec.cameras],
        "jpeg_bytes": jpeg_bytes,
        "requests_per_variant": args.n * args.blocks,
        "service_access_log": not args.no_access_log,
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "variants": variants,
        "jpeg_decode_tight_loop_ms_p50": r3(np.median(tight)),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
