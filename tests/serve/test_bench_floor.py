"""bench/serve_floor.py: the service and the minimal servers answer the same frames; one JSON object."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from contract_model import build_contract_model
from serve_helpers import run_bench


def run_floor(*args: str) -> subprocess.CompletedProcess[str]:
    return run_bench("serve_floor.py", *args)


def test_floor_serves_every_variant_and_prints_its_figures(tmp_path: Path) -> None:
    # 224x224 frames, as in the issue: decoding the two JPEGs is then clearly more than the protocol alone
    model = build_contract_model(tmp_path / "m224.onnx", height=224, width=224)
    r = run_floor("--model", str(model), "--n", "6", "--blocks", "2")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)  # one JSON object, nothing else on stdout
    assert out["requests_per_variant"] == 12 and out["service_access_log"] is True
    names = {"zenoh_service", "zenoh_minimal", "zenoh_minimal_no_jpeg", "http_service", "http_minimal"}
    assert set(out["variants"]) == names
    for name, v in out["variants"].items():
        assert v["e2e_ms_p50"] > v["overhead_ms_p50"] > 0, name
        assert v["inference_ms_p50"] > 0, name
        assert ("service_minor_faults_per_request" in v) == name.endswith("_service"), name
    # the variant that skips the JPEG decode really skips it
    v = out["variants"]
    assert v["zenoh_minimal_no_jpeg"]["server_decode_ms_p50"] < v["zenoh_minimal"]["server_decode_ms_p50"]
    assert out["jpeg_decode_tight_loop_ms_p50"] > 0


def test_floor_feeds_a_diffusion_models_noise(models: dict[str, Path]) -> None:
    r = run_floor("--model", str(models["diffusion"]), "--n", "3", "--blocks", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["variants"]["zenoh_minimal"]["inference_ms_p50"] > 0


def test_floor_refuses_empty_runs() -> None:
    r = run_floor("--n", "0")
    assert r.returncode == 2 and "--n and --blocks must be at least 1" in r.stderr, r.stderr[-500:]
