"""Paired A/B of two service variants on one machine, for changes smaller than the machine's noise. Prints ONE JSON object.

    python bench/serve_ab.py --model m.onnx --b "arg:--no-access-log"
    python bench/serve_ab.py --model m.onnx --a "tree:/tmp/base" --b "tree:."     # HEAD vs the working tree
    python bench/serve_ab.py --model m.onnx --b "env:NR3D_MAX_BATCH=1"

A variant is a space-separated list of ``arg:<uvicorn argument>``, ``env:<NAME>=<value>`` and ``tree:<path>``
(a checkout whose ``nr3d_serve`` the service imports, through PYTHONPATH; default: this one). Both services run
at once (real uvicorn subprocesses, Zenoh on loopback), and the single robot's requests alternate between them
in ``--blocks`` blocks of ``--per-block``: whatever else the machine does falls on both alike. Per variant the
median over blocks of each block's p50 overhead (end to end minus the server's inference time), for Zenoh and
for HTTP (protocol frames on a kept-alive connection); and the median over blocks of the per-block ratio B / A,
which is the figure to quote (absolute levels on a shared machine move between runs, the ratio much less).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from serve_latency import frame_for, timed  # bench/ is on sys.path when run as a script

from nr3d_serve.process import ServiceProcess
from nr3d_serve.remote import HttpPolicy, ZenohPolicy
from nr3d_serve.runtime import OnnxPolicy
from nr3d_serve.zenoh_config import build_zenoh_config, open_session

REPO = Path(__file__).resolve().parents[1]


def parse_variant(text: str) -> tuple[list[str], dict[str, str], Path]:
    """``"arg:--x env:K=V tree:PATH"`` -> (uvicorn args, environment, tree)."""
    args, env, tree = [], {}, REPO
    for tok in text.split():
        kind, sep, val = tok.partition(":")
        if not sep or not val:
            raise SystemExit(
                f"variant token {tok!r}: expected arg:<uvicorn argument>, env:NAME=value or tree:PATH"
            )
        if kind == "arg":
            args.append(val)
        elif kind == "env":
            name, eq, value = val.partition("=")
            if not eq or not name:
                raise SystemExit(f"variant token {tok!r}: env needs NAME=value")
            env[name] = value
        elif kind == "tree":
            tree = Path(val).resolve()
            if not (tree / "nr3d_serve" / "app.py").is_file():
                raise SystemExit(f"variant token {tok!r}: {tree} has no nr3d_serve/app.py")
        else:
            raise SystemExit(f"variant token {tok!r}: unknown kind {kind!r} (arg, env or tree)")
    return args, env, tree


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="an exported .onnx policy")
    ap.add_argument("--a", default="", help="variant A (default: the service as it is)")
    ap.add_argument("--b", default="", help="variant B")
    ap.add_argument("--threads", type=int, default=1, help="server intra-op threads")
    ap.add_argument("--blocks", type=int, default=10)
    ap.add_argument("--per-block", type=int, default=60, help="requests per transport per block")
    args = ap.parse_args(argv)
    if args.blocks < 1 or args.per_block < 5:
        raise SystemExit("--blocks must be >= 1 and --per-block >= 5")

    spec = OnnxPolicy(args.model, threads=1).spec
    make, jpeg_bytes = frame_for(spec)
    tmp = Path(tempfile.mkdtemp(prefix="nr3d-ab-"))
    variants = {"a": parse_variant(args.a), "b": parse_variant(args.b)}
    services = {}
    for name, (uv_args, env, tree) in variants.items():
        path = os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        services[name] = ServiceProcess(
            args.model,
            log_path=tmp / f"service_{name}.log",
            env={"NR3D_MAX_FRAME_AGE_MS": "0", **env, "PYTHONPATH": path},
            threads=args.threads,
            log_level="info",  # uvicorn's default, as `uvicorn nr3d_serve.app:app` runs
            # uvicorn puts --app-dir (default: the current directory) first on sys.path, ahead of PYTHONPATH:
            # without this, run from a checkout, both variants would import that checkout's nr3d_serve
            uvicorn_args=[*uv_args, "--app-dir", str(tree)],
        )
    blocks: dict[str, dict[str, list[float]]] = {n: {"zenoh": [], "http": []} for n in services}
    sessions = []
    try:
        for s in services.values():
            s.start()
        pols = {}
        for name, s in services.items():
            sess = open_session(build_zenoh_config("peer", connect=s.endpoint))
            sessions.append(sess)
            time.sleep(0.3)
            pols[name] = (ZenohPolicy(sess, "ab", timeout=10.0), HttpPolicy(s.url, timeout=30.0))
        for zp, hp in pols.values():  # warm-up
            timed(zp, make, "ab", 30)
            timed(hp, make, "ab", 30)
        for _ in range(args.blocks):
            for name, (zp, hp) in pols.items():
                for transport, pol in (("zenoh", zp), ("http", hp)):
                    e2e, inf, _ = timed(pol, make, "ab", args.per_block)
                    blocks[name][transport].append(float(np.median(np.subtract(e2e, inf))))
        for _, hp in pols.values():
            hp.close()
    finally:
        for sess in sessions:
            sess.close()
        for s in services.values():
            s.stop()

    out: dict[str, object] = {"model": str(args.model), "jpeg_bytes_per_frame": jpeg_bytes}
    out.update({"a": args.a or "(as it is)", "b": args.b or "(as it is)", "blocks": args.blocks})
    out["per_block"] = args.per_block
    for name in services:
        for transport in ("zenoh", "http"):
            out[f"{name}_{transport}_overhead_ms_p50"] = round(float(np.median(blocks[name][transport])), 3)
    for transport in ("zenoh", "http"):
        ratio = np.divide(blocks["b"][transport], blocks["a"][transport])
        out[f"{transport}_overhead_ratio_b_over_a"] = round(float(np.median(ratio)), 3)
    out["cpu_count"] = os.cpu_count()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
